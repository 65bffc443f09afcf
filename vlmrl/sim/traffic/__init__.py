"""Background traffic: vehicles that follow random lane routes with IDM and yield at junctions.

All vehicle state lives in arrays indexed by slot (fleet). A vehicle is a position s along the first lane
of its path, a short FIFO of lanes extended at random along the lane graph as it is consumed (paths).
Each step (orchestrated, in this order, by Traffic.step in traffic):

1. leaders: the nearest vehicle (or the ego) ahead on each path, through junctions (leaders);
2. junction reservation: a vehicle approaching a junction is granted the connector lanes it will drive
   first come, first served unless a conflicting one is occupied, else it stops at the entry (junctions);
3. IDM gives the acceleration (desired speed lowered ahead of curves); speeds never go negative and a
   vehicle never moves past its leader's bumper;
4. boxes are tested for overlap (contacts): crashed vehicles freeze, then leave; stuck vehicles and
   cycles of vehicles blocking each other (deadlocks) are removed and respawned away from the ego
   (upkeep, spawning); stopped time is accumulated before any respawn so gridlock stays visible.

Python loops run only over events (a vehicle passing onto its next lane, a spawn, a grant request).
"""

from vlmrl.sim.traffic.interface import Obstacle, TrafficEvents, TrafficParams
from vlmrl.sim.traffic.traffic import Traffic

__all__ = ["Obstacle", "Traffic", "TrafficEvents", "TrafficParams"]
