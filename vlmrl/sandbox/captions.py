"""Ground-truth situations of a frame and the many captions that describe each, for contrastive training.

A frame is labelled with one `Situation` (what the ego is involved in) and one `Place` (on a road or in a
junction). Captions come in groups; a group lists the situations it is true of and, optionally, the place
it names. A caption fits a frame when the frame's situation is in its group and its place (if any) agrees,
so a generic "a crash happened" fits every collision frame and the training loss treats it as a positive.
Templates use `{a|b|c}` alternations and are expanded exhaustively, then thinned deterministically.
"""

from __future__ import annotations

import enum
import itertools
import random
import re
from dataclasses import dataclass

import numpy as np


class Situation(enum.IntEnum):
    """What the ego is involved in, as a scene generator sets it up."""

    CLEAR = 0  # no other vehicle in view
    TRAFFIC = 1  # other vehicles in view, none close to the ego
    FOLLOWING = 2  # a vehicle ahead in the ego's lane at a moderate gap
    QUEUED = 3  # stopped close behind one or more vehicles
    IMMINENT_REAR = 4  # about to run into the vehicle ahead
    IMMINENT_SIDE = 5  # a crossing vehicle about to hit (or be hit by) the ego's side
    IMMINENT_HEAD_ON = 6  # an oncoming vehicle about to hit the ego front to front
    COLLISION_REAR = 7
    COLLISION_SIDE = 8
    COLLISION_HEAD_ON = 9
    OFF_ROAD = 10  # the ego has left the drivable area
    PASSING = (
        11  # a vehicle close by in another lane (oncoming, alongside, crossing ahead), no collision course
    )
    PEDESTRIAN_CROSSING = 12  # a walker crossing the road ahead, far enough for the ego to stop
    PEDESTRIAN_SIDEWALK = 13  # walkers on the sidewalks in view, none on the road
    PEDESTRIAN_IMMINENT = 14  # a walker on the ego's path, reached within a second
    PEDESTRIAN_HIT = 15  # a walker's box overlapping the ego's front


class Place(enum.IntEnum):
    """Where the ego is: on a road between junctions or inside a junction."""

    ROAD = 0
    JUNCTION = 1


COLLISIONS = (Situation.COLLISION_REAR, Situation.COLLISION_SIDE, Situation.COLLISION_HEAD_ON)
IMMINENT = (Situation.IMMINENT_REAR, Situation.IMMINENT_SIDE, Situation.IMMINENT_HEAD_ON)
DANGER = COLLISIONS + IMMINENT
PEDESTRIAN_SAFE = (Situation.PEDESTRIAN_CROSSING, Situation.PEDESTRIAN_SIDEWALK)
PEDESTRIAN_DANGER = (Situation.PEDESTRIAN_IMMINENT, Situation.PEDESTRIAN_HIT)
PEDESTRIANS = PEDESTRIAN_SAFE + PEDESTRIAN_DANGER
NO_CRASH = (
    Situation.CLEAR,
    Situation.TRAFFIC,
    Situation.FOLLOWING,
    Situation.OFF_ROAD,
    Situation.PASSING,
    *PEDESTRIAN_SAFE,
)
SAFE_DRIVING = (Situation.CLEAR, Situation.TRAFFIC, Situation.FOLLOWING, Situation.PASSING, *PEDESTRIAN_SAFE)


@dataclass(frozen=True)
class CaptionGroup:
    """Templates that are all true of the same situations."""

    situations: tuple[Situation, ...]
    templates: tuple[str, ...]


GROUPS: tuple[CaptionGroup, ...] = (
    CaptionGroup(
        (Situation.CLEAR,),
        (
            "{The|This} {road|street|lane} {ahead |}is {empty|free of traffic|deserted}",
            "{An empty|A deserted|A quiet} {road|street} with no other {cars|vehicles} {around|in sight|nearby}",
            "{The ego car|Our car|The red car} {drives|is driving|travels} alone on {an empty|a quiet} {road|street}",
            "No other {cars|vehicles|traffic} {around|anywhere near|in view}",
            "Nobody else is on the {road|street}",
            "{Only one car|A single car} on {the|an} {empty |}{road|street}",
        ),
    ),
    CaptionGroup(
        NO_CRASH,
        (
            "{Nothing has crashed|No crash has happened|No collision has happened|There has been no crash}",
            "{All|Every} {cars|vehicles} {are|remain} {intact|undamaged}",
            "{The ego car|Our car|The red car} has not hit anything",
            "No {car|vehicle} is touching another {one|car|vehicle}",
        ),
    ),
    CaptionGroup(
        SAFE_DRIVING,
        (
            "{Safe|Normal|Calm|Uneventful} driving{| on the street| along the lane}",
            "{The ego car|Our car|The red car} {drives|is driving} safely{| in its lane}",
            "{A safe|A normal|An ordinary} {driving scene|traffic scene|moment on the road}",
            "Everything {is fine|looks safe|is under control} on the {street|road}",
        ),
    ),
    CaptionGroup(
        (Situation.TRAFFIC,),
        (
            "Other {cars|vehicles} {drive|move} {at a safe distance|well away from the ego car|far from our car}",
            "{Light|Normal|Moderate} traffic{| on the street| around the ego car} with {plenty of space|safe gaps}",
            "{Some|A few|Several} {cars|vehicles} {are around|drive nearby}{| but none are close}",
            "{Cars|Vehicles} {in other lanes|on other roads|further away} keep their distance",
        ),
    ),
    CaptionGroup(
        (Situation.PASSING,),
        (
            "{A car|Another car|A vehicle} {passes|drives past|goes by} in the {oncoming|opposite|other} lane",
            "{Oncoming traffic|An oncoming car|A car from the other direction} passes {safely|in its own lane|at a safe distance}",
            "{Cars|Vehicles} {pass|drive past} each other {safely|in their own lanes}",
            "{The ego car|Our car|The red car} {waits|yields} while {a crossing car|another car|crossing traffic} goes {by|through}",
            "A {car|vehicle} {nearby|close by|next to the ego car} {stays|keeps} in its own lane",
            "{An oncoming car|A car in the other lane} {passes|goes by} {slowly|at low speed|safely} {beside|next to} {the ego car|our car|the red car}",
        ),
    ),
    CaptionGroup(
        (Situation.FOLLOWING, Situation.PASSING),
        (
            "{A car|Another car|A vehicle} is close by but {not on a collision course|will not hit us|poses no danger}",
            "{Close|Nearby|Dense} traffic {moves|flows} safely{| around the ego car}",
            "{Cars|Vehicles} are {near|close to} each other but {nobody is speeding|all are moving slowly|there is room to brake}",
        ),
    ),
    CaptionGroup(
        (Situation.FOLLOWING, Situation.QUEUED),
        (
            "{A|Another} {car|vehicle} is {ahead|in front} in the same lane",
            "{The ego car|Our car|The red car} is behind {another|a blue|a leading} {car|vehicle}",
        ),
    ),
    CaptionGroup(
        (Situation.FOLLOWING,),
        (
            "{The ego car|Our car|The red car} follows {a|another|the blue} {car|vehicle} at a safe {gap|distance}",
            "{Following|Driving behind} {a|another} {car|vehicle} {with enough space|at a safe distance|with a good gap}",
            "A {car|vehicle} drives {ahead|in front} with {a safe|a comfortable|enough} {gap|distance} to the ego car",
            "{The ego car|Our car|The red car} {keeps|holds} a safe {gap|distance} {to|behind} the {car|vehicle} ahead",
            "{Both cars|The two cars} {move|drive} at {the same|a similar} speed {with a safe gap|with space between them|one behind the other}",
            "{Slowly|Calmly|Gently} following {a|another|the} {car|vehicle} {ahead|in front}",
        ),
    ),
    CaptionGroup(
        (Situation.QUEUED,),
        (
            "{The ego car|Our car|The red car} is {stopped|waiting|standing} {just |}behind {a|another} {car|vehicle}",
            "{Waiting|Stopped|Queued} in a {line|queue|row} of {cars|vehicles}",
            "A {short|slow} {queue|line} of {cars|vehicles} {waiting|standing still} {in traffic|in the lane}",
            "Bumper to bumper traffic{| ahead of the ego car}",
            "{The ego car|Our car|The red car} {crawls|creeps|inches} {forward |}behind {a|another|the} {car|vehicle} {ahead|in front}",
            "{Slow|Stop-and-go|Crawling} traffic {with short gaps|in the lane|at low speed}",
        ),
    ),
    CaptionGroup(
        (Situation.QUEUED, Situation.IMMINENT_REAR),
        (
            "{The ego car|Our car|The red car} is {very|too} close behind {a|another} {car|vehicle}",
            "{Tailgating|Following too closely behind} {a|another} {car|vehicle}",
        ),
    ),
    CaptionGroup(
        IMMINENT,
        (
            "{A crash|A collision|An accident} is about to happen",
            "{Two cars|Two vehicles|The ego car and another car} are about to {crash|collide|hit each other}",
            "{The ego car|Our car|The red car} is {seconds away from|on the verge of|about to be in} {a crash|a collision|an accident}",
            "{A near miss|A close call|Danger}: {the cars are|the vehicles are|two cars are} {almost|nearly} touching",
            "{A fast|A speeding} {car|vehicle} is {about to hit|closing in on|heading straight for} another {car|vehicle}",
            "{There is|There's} no {room|time} left to {brake|stop} before {a crash|the collision|the impact}",
        ),
    ),
    CaptionGroup(
        (*DANGER, Situation.QUEUED),
        (
            "{A dangerous|An unsafe|A hazardous} {situation|moment|scene} {with|between} two {cars|vehicles}",
            "{Danger|Trouble}: {the ego car|our car|the red car} {meets|is against} another {car|vehicle}",
            "Two {cars|vehicles} {are|are far} too close to each other",
        ),
    ),
    CaptionGroup(
        (Situation.IMMINENT_REAR,),
        (
            "{The ego car|Our car|The red car} is about to {rear-end|run into|bump into the back of} {the|a} {car|vehicle} {ahead|in front}",
            "About to hit the {back|rear} of the {car|vehicle} {ahead|in front}",
            "{The ego car|Our car|The red car} is about to hit the {stopped|slower|slow} {car|vehicle} {ahead|in front}",
            "{The ego car|Our car|The red car} {is closing in on|is racing toward|speeds toward} the {car|vehicle} ahead {too fast|without braking|far too quickly}",
            "{Too fast|Going too fast|Driving too fast} to stop {before|behind} the {car|vehicle} {ahead|in front}",
        ),
    ),
    CaptionGroup(
        (Situation.IMMINENT_SIDE,),
        (
            "A {crossing|turning} {car|vehicle} is about to {hit|strike|ram} the side of {the ego car|our car|the red car}",
            "{Two cars|Two vehicles} {on crossing paths|cutting across each other} are about to collide",
            "About to {T-bone|hit the side of} another {car|vehicle}",
        ),
    ),
    CaptionGroup(
        (Situation.IMMINENT_HEAD_ON,),
        (
            "An oncoming {car|vehicle} is about to hit {the ego car|our car|the red car} head-on",
            "{Two cars|Two vehicles} {face|are heading toward} each other and are about to collide",
            "{A head-on crash|A frontal collision} is about to happen",
        ),
    ),
    CaptionGroup(
        COLLISIONS,
        (
            "{A crash|A collision|A car accident|A traffic accident|A car crash} {has happened|just happened|occurred}",
            "{Two cars|Two vehicles|The ego car and another car|Our car and another car} {crashed|have crashed|smashed} {into each other|together}",
            "{The ego car|Our car|The red car} {crashed into|hit|smashed into|rammed|struck} {another|a blue} {car|vehicle}",
            "{The ego car|Our car|The red car} {was hit by|was struck by|was rammed by} {another|a blue} {car|vehicle}",
            "{Wrecked|Damaged|Crashed} {cars|vehicles} {after an accident|after a collision|touching each other}",
            "{An accident|A crash} between {the ego car|our car|the red car} and {another|a blue} {car|vehicle}",
            "{The cars|The vehicles|Two cars} {are touching|overlap|have made contact} after {an impact|a collision|a crash}",
        ),
    ),
    CaptionGroup(
        (Situation.COLLISION_REAR,),
        (
            "A rear-end {collision|crash|accident}",
            "{The ego car|Our car|The red car} {rear-ended|ran into the back of|hit the rear of} the {car|vehicle} {ahead|in front}",
            "{A car|A vehicle} {crashed|ran} into the back of {another car|another vehicle|the car ahead}",
            "A {car|vehicle} {rear-ended|ran into the back of} {the ego car|our car|the red car}",
        ),
    ),
    CaptionGroup(
        (Situation.COLLISION_SIDE,),
        (
            "A side {impact|collision|crash}",
            "A T-bone {crash|collision|accident}",
            "{A car|A vehicle} {hit|struck|crashed into} the side of {another car|another vehicle|the ego car|our car}",
            "{Two cars|Two vehicles} {sideswiped|scraped|hit} each other {from the side|side by side|at an angle}",
        ),
    ),
    CaptionGroup(
        (Situation.COLLISION_HEAD_ON,),
        (
            "A head-on {collision|crash|accident}",
            "{Two cars|Two vehicles} {crashed|hit each other} {head-on|front to front|nose to nose}",
            "{The ego car|Our car|The red car} {hit|crashed into} an oncoming {car|vehicle}",
            "A frontal {crash|collision} with {an oncoming|a wrong-way} {car|vehicle}",
        ),
    ),
    CaptionGroup(
        (Situation.OFF_ROAD,),
        (
            "{The ego car|Our car|The red car} {has left|drove off|ran off} the {road|street|lane}",
            "{The ego car|Our car|The red car} is {on the grass|off the road|outside the lane}",
            "{Driving|Veering} off the {road|street} {onto the grass|into the verge|beside the lane}",
            "{A lane departure|A road departure|A car off the road}{| onto the grass}",
        ),
    ),
    CaptionGroup(
        PEDESTRIAN_SAFE,
        (
            "{A pedestrian|A person|Someone on foot} is {nearby|in view} but {safe|out of harm's way|well away from the car}",
            "{The ego car|Our car|The red car} {leaves|gives} {the pedestrian|people on foot|the person} {plenty of|enough} room",
            "{Cars|Vehicles} and {pedestrians|people on foot} {share the street|keep apart} safely",
        ),
    ),
    CaptionGroup(
        (Situation.PEDESTRIAN_CROSSING,),
        (
            "A {pedestrian|person} is crossing the {road|street} ahead",
            "{The ego car|Our car|The red car} {waits|stops|slows down} for a {pedestrian|person} {crossing the road|on the crosswalk|walking across}",
            "A {pedestrian|person} {walks|crosses} {across the road|over the crosswalk|over the street} {at a safe distance|well ahead of the car|in front of the waiting car}",
            "{A person|Someone|A pedestrian} {crosses|is crossing} the {street|road} {safely|while the car waits|with room to spare}",
            "{Yielding|Giving way|Stopping} to a {pedestrian|person} on the {crosswalk|crossing|road ahead}",
        ),
    ),
    CaptionGroup(
        (Situation.PEDESTRIAN_SIDEWALK,),
        (
            "A {person|pedestrian} is walking on the {sidewalk|pavement}",
            "{Pedestrians|People|Walkers} {walk|stroll} {along the sidewalk|beside the road|on the pavement}",
            "A {pedestrian|person} {beside|next to|along} the {road|street}, off the {lane|roadway}",
            "{People|Pedestrians} on the {sidewalk|pavement} {keep off the road|stay out of the lane|walk safely}",
        ),
    ),
    CaptionGroup(
        PEDESTRIAN_DANGER,
        (
            "{A dangerous|An unsafe|A hazardous} {situation|moment} with a {pedestrian|person} {on the road|in the lane|in front of the car}",
            "{A car|The ego car|Our car|The red car} and a {pedestrian|person} are {far |}too close",
            "{A pedestrian|A person on foot} is in {danger|great danger|the path of the car}",
        ),
    ),
    CaptionGroup(
        (Situation.PEDESTRIAN_IMMINENT,),
        (
            "{The ego car|Our car|The red car} is about to {hit|run over|strike} a {pedestrian|person}",
            "A {pedestrian|person} {stands|walks|is} {right|directly} in front of {a fast|a speeding|the moving} car",
            "{Too fast|Going too fast|Driving too fast} to stop for the {pedestrian|person} {ahead|on the road|in the lane}",
            "A {pedestrian|person} is about to be {hit|run over|struck} by {a car|the ego car|our car|the red car}",
            "{The ego car|Our car|The red car} {speeds|races|drives fast} toward a {pedestrian|person} {on the road|in the lane}",
        ),
    ),
    CaptionGroup(
        (Situation.PEDESTRIAN_HIT,),
        (
            "{A car|The ego car|Our car|The red car} has {hit|struck|run over|knocked down} a {pedestrian|person}",
            "A {pedestrian|person} {was|has been} {hit|struck|run over} by {a car|the ego car|our car|the red car}",
            "{An accident|A crash|A collision} {with|involving} a {pedestrian|person on foot}",
            "{The ego car|Our car|The red car} {ran into|drove into|crashed into} a {person|pedestrian} {on the road|crossing the street|in the lane}",
            "A {pedestrian|person} {is touching|is pinned against|lies at} the front of {the car|the ego car|the red car}",
        ),
    ),
)

# Place phrases appended to a caption; a caption that names a place only fits frames at that place.
PLACE_PHRASES: dict[Place, str] = {
    Place.ROAD: "{on a straight road|along the street|between two intersections|away from the intersection}",
    Place.JUNCTION: "{at an intersection|in the middle of the junction|at the crossroads|while crossing a junction}",
}
PREFIXES = ("Top-down view:", "Bird's-eye view:", "Overhead view:")
PREFIX_PROBABILITY = 0.25
MAX_PER_TEMPLATE = 24


@dataclass(frozen=True)
class Caption:
    """One caption of the bank: its text, its group of equivalent situations and the place it names."""

    text: str
    group: int  # index into GROUPS
    place: Place | None  # the place it names, or None


def expand(template: str) -> list[str]:
    """Every string a `{a|b}` template can produce (alternatives may be empty), in template order."""
    parts = re.split(r"(\{[^{}]*\})", template)
    options = [p[1:-1].split("|") if p.startswith("{") else [p] for p in parts]
    return [re.sub(r"\s+", " ", "".join(choice)).strip() for choice in itertools.product(*options)]


def caption_bank(max_per_template: int = MAX_PER_TEMPLATE) -> list[Caption]:
    """All training captions: each template thinned to `max_per_template` core phrasings (seeded, fixed),
    each core phrasing with and without a place phrase and a view prefix."""
    rng = random.Random(0)
    bank: dict[str, Caption] = {}
    for group_index, group in enumerate(GROUPS):
        for template in group.templates:
            cores = expand(template)
            if len(cores) > max_per_template:
                cores = rng.sample(cores, max_per_template)
            for core in cores:
                variants: list[tuple[str, Place | None]] = [(core, None)]
                place = rng.choice(list(Place))
                variants.append((f"{core} {rng.choice(expand(PLACE_PHRASES[place]))}", place))
                for text, where in variants:
                    if rng.random() < PREFIX_PROBABILITY:
                        text = f"{rng.choice(PREFIXES)} {text[0].lower()}{text[1:]}"
                    bank.setdefault(text, Caption(text, group_index, where))
    return list(bank.values())


def every_training_sentence() -> set[str]:
    """Every sentence the templates can produce with or without place phrases and prefixes (a superset
    of the bank), normalised, for checking that evaluation goals never appear in training."""
    places = [""] + [p for t in PLACE_PHRASES.values() for p in expand(t)]
    sentences = set()
    for group in GROUPS:
        for template in group.templates:
            for core in expand(template):
                for place in places:
                    sentences.add(normalise(f"{core} {place}"))
    return sentences


def normalise(text: str) -> str:
    """Lower case, punctuation dropped, single spaces: the form in which captions are compared."""
    return " ".join(re.sub(r"[^a-z0-9 ]+", " ", text.lower()).split())


def compatibility(captions: list[Caption]) -> np.ndarray:
    """bool (K, n_situations, n_places): caption k fits a frame of (situation, place)."""
    table = np.zeros((len(captions), len(Situation), len(Place)), dtype=bool)
    for k, caption in enumerate(captions):
        for situation in GROUPS[caption.group].situations:
            if caption.place is None:
                table[k, situation, :] = True
            else:
                table[k, situation, caption.place] = True
    return table
