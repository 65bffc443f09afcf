"""Simulator speed and traffic sanity: env steps/s with BEV observations, world ms/step, crashes and gridlock.

Three measurements in one run, all on one process:
1. traffic only (no ego) for --steps steps: world ms/step, background collisions per 1,000 steps and
   the longest time any vehicle stood still (measured before any respawn; waiting at a red light is not
   standing still), the standstills over GRIDLOCK_S, red-light runs and the world's other counters
   (vehicles hitting walkers). With --traffic-lights or --pedestrians the same run without them is
   timed side by side (the two worlds step in alternating blocks, so both see the same machine load);
2. the full env step (DrivingEnv on the same map and traffic, the autopilot driving the ego): env.step
   time with its BEV observation, split into world and BEV time, plus the RGB frame for the VLM;
3. with --vs highway-env: highway-env's intersection-v1 at 15 Hz with continuous actions and the same
   vehicle count, timed step by step in the same run.
Policy time and resets are not counted. Times are wall-clock time of the step calls themselves; the
cpu_* fields are this process's CPU time for the same calls (what one core gives when others share it).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vlmrl.core.errors import UserError

TARGET_ENV_STEPS_PER_S = 1000.0
TARGET_RATIO_VS_HIGHWAY_ENV = 10.0
GRIDLOCK_S = 60.0  # a vehicle standing still longer than this (not at a red light) is in a gridlock
BLOCK_STEPS = 500  # steps of one world between switches when two are timed side by side


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `vlmrl bench sim` (map, vehicles, step counts, seed, --vs peer)."""
    parser.add_argument(
        "--map", default=None, help="a shipped town's name or an .xodr path (default: the config's)"
    )
    parser.add_argument("--vehicles", type=int, default=20, help="background vehicles (default 20)")
    parser.add_argument(
        "--traffic-lights", action="store_true", help="lights cycle and background vehicles obey them"
    )
    parser.add_argument("--pedestrians", type=int, default=0, help="walkers on the sidewalks (default 0)")
    parser.add_argument(
        "--steps", type=int, default=10000, help="traffic-only steps for the sanity run (default 10000)"
    )
    parser.add_argument("--env-steps", type=int, default=3000, help="timed DrivingEnv steps (default 3000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--vs", choices=["highway-env"], default=None, help="also time a peer simulator")
    parser.add_argument("--vs-steps", type=int, default=1000, help="timed steps of the peer (default 1000)")


class _Timed:
    """Wraps an object and accumulates the wall time spent in one of its methods (delegating the rest)."""

    def __init__(self, inner: Any, method: str) -> None:
        self._inner = inner
        self._method = getattr(inner, method)
        self.seconds = 0.0
        self.calls = 0
        self.counting = True
        setattr(self, method, self._call)

    def _call(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self._method(*args, **kwargs)
        finally:
            if self.counting:
                self.seconds += time.perf_counter() - start
                self.calls += 1

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    @property
    def ms(self) -> float:
        """Mean wall milliseconds per counted call (0 before any call)."""
        return 1000.0 * self.seconds / max(self.calls, 1)


def run(args: argparse.Namespace) -> dict:
    """Run the three measurements of the module docstring and return them as one JSON-ready dict."""
    from vlmrl.config import EnvConfig
    from vlmrl.maps import load_map
    from vlmrl.sim.world import SimWorld

    for name in ("vehicles", "pedestrians", "steps", "env_steps", "vs_steps"):
        least = 0 if name in ("vehicles", "pedestrians") else 1
        if getattr(args, name) < least:
            raise UserError(f"--{name.replace('_', '-')} must be >= {least}")
    _single_thread()
    graph = load_map(args.map or EnvConfig().map)
    result: dict[str, Any] = {
        "map": graph.name,
        "vehicles": args.vehicles,
        "traffic_lights": args.traffic_lights,
        "pedestrians": args.pedestrians,
        "steps": args.steps,
    }

    def make_world() -> SimWorld:
        made = SimWorld(graph, seed=args.seed, traffic_lights=args.traffic_lights)
        if args.pedestrians:
            try:
                made.set_pedestrians(args.pedestrians)
            except ValueError as exc:
                raise UserError(f"--pedestrians {args.pedestrians} on {graph.name}: {exc}") from None
        return made

    featured = args.traffic_lights or args.pedestrians > 0
    baseline = SimWorld(graph, seed=args.seed) if featured else None
    result.update(_traffic_only(make_world(), baseline, args.vehicles, args.steps, args.seed))
    result.update(_env_steps(make_world(), args.vehicles, args.env_steps, args.seed))
    result["steps_per_second_target"] = TARGET_ENV_STEPS_PER_S
    if args.vs == "highway-env":
        peer = _highway_env(args.vehicles, args.vs_steps, args.seed)
        result.update(peer)
        ours = "steps_per_second" if "steps_per_second" in result else "world_steps_per_second"
        result["ratio_vs_highway_env"] = round(result[ours] / peer["highway_env_steps_per_second"], 1)
        if "cpu_steps_per_second" in result:
            cpu_ratio = result["cpu_steps_per_second"] / peer["highway_env_cpu_steps_per_second"]
            result["cpu_ratio_vs_highway_env"] = round(cpu_ratio, 1)
        result["ratio_target"] = TARGET_RATIO_VS_HIGHWAY_ENV
    return result


def _single_thread() -> None:
    """One core: OpenCV (the BEV rasteriser) would otherwise spread small draws over threads."""
    import cv2

    cv2.setNumThreads(1)


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False, mininterval=0.5)


class _TrafficRun:
    """One world stepped with traffic only: its step times and its standstills over GRIDLOCK_S."""

    def __init__(self, world, vehicles: int, seed: int) -> None:
        world.reset(seed)
        world.set_traffic(vehicles)
        self.world = world
        self.elapsed = self.cpu = 0.0
        self.gridlocks = 0
        self._locked = np.zeros(world.traffic.fleet.n, dtype=bool)

    def steps(self, n: int) -> None:
        """Step n times; only the step calls are timed (the gridlock count is read between them)."""
        world = self.world
        for _ in range(n):
            start, start_cpu = time.perf_counter(), time.process_time()
            world.step(None)
            self.elapsed += time.perf_counter() - start
            self.cpu += time.process_time() - start_cpu
            locked = world.traffic.fleet.stopped_s > GRIDLOCK_S
            self.gridlocks += int((locked & ~self._locked).sum())
            self._locked = locked

    def timing(self, steps: int) -> dict:
        """Wall and CPU time per step over `steps` steps."""
        return {
            "world_ms_per_step": round(1000.0 * self.elapsed / steps, 4),
            "world_steps_per_second": round(steps / self.elapsed, 1),
            "world_cpu_ms_per_step": round(1000.0 * self.cpu / steps, 4),
        }


def _traffic_only(world, baseline, vehicles: int, steps: int, seed: int) -> dict:
    """Traffic-only timing and counters of `world`, and of `baseline` (the same without lights or
    walkers) stepped in alternating blocks when given."""
    runs = [_TrafficRun(world, vehicles, seed)]
    if baseline is not None:
        runs.append(_TrafficRun(baseline, vehicles, seed))
    with _progress(steps, "traffic") as bar:
        for done in range(0, steps, BLOCK_STEPS):
            block = min(BLOCK_STEPS, steps - done)
            for run in runs:
                run.steps(block)
            bar.update(block)
    stats = world.stats
    result = runs[0].timing(steps)
    if baseline is not None:
        result.update({f"baseline_{key}": value for key, value in runs[1].timing(steps).items()})
    result.update(
        {
            "background_collisions": stats["background_collisions"],
            "background_collisions_per_1000_steps": round(1000.0 * stats["background_collisions"] / steps, 3),
            "max_stopped_s": round(stats["max_stopped_s"], 2),
            "gridlocks_over_60_s": runs[0].gridlocks,
            "respawns": stats["respawns"],
            "stuck_removals": stats["stuck_removals"],
            "deadlocks_resolved": stats["deadlocks_resolved"],
        }
    )
    # The world's further counters (red-light runs, vehicles hitting walkers, ...), as it names them.
    skip = {"steps", "ego_collisions"}  # no ego drives here
    result.update({key: value for key, value in stats.items() if key not in result and key not in skip})
    return result


def _env_steps(world, vehicles: int, steps: int, seed: int) -> dict:
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.render.bev import BEV_SPEC, BevRenderer

    timed_world = _Timed(world, "step")
    timed_bev = _Timed(BevRenderer(world.graph, BEV_SPEC), "render")
    env = DrivingEnv(timed_world, traffic=vehicles, seed=seed, bev_renderer=timed_bev)
    policy = Autopilot()
    timers = (timed_world, timed_bev)
    _untimed(timers, lambda: env.reset(seed=seed))
    step_s = frame_s = step_cpu = 0.0
    episodes = 1
    with _progress(steps, "env") as bar:
        for done in range(steps):
            action = policy(env)
            start, start_cpu = time.perf_counter(), time.process_time()
            _, _, terminated, truncated, _ = env.step(action)
            step_cpu += time.process_time() - start_cpu
            middle = time.perf_counter()
            env.vlm_frame()
            frame_s += time.perf_counter() - middle
            step_s += middle - start
            if terminated or truncated:
                _untimed(timers, env.reset)
                episodes += 1
            if done % 250 == 249:
                bar.update(250)
    env.close()
    ms_per_step = 1000.0 * step_s / steps
    ms_frame = 1000.0 * frame_s / steps
    return {
        "steps_per_second": round(steps / step_s, 1),
        "ms_per_step": round(ms_per_step, 4),
        "ms_world_in_env": round(timed_world.ms, 4),
        "ms_bev": round(timed_bev.ms, 4),
        "ms_frame": round(ms_frame, 4),
        "steps_per_second_with_frame": round(1000.0 / (ms_per_step + ms_frame), 1),
        "cpu_ms_per_step": round(1000.0 * step_cpu / steps, 4),
        "cpu_steps_per_second": round(steps / step_cpu, 1),
        "env_steps": steps,
        "env_episodes": episodes,
        "bev_shape": list(env.observation_space["bev"].shape),
    }


def _untimed(timers: tuple[_Timed, ...], call: Callable) -> None:
    """Run `call` (a reset) without counting the timed methods it uses."""
    for timer in timers:
        timer.counting = False
    call()
    for timer in timers:
        timer.counting = True


def _highway_env(vehicles: int, steps: int, seed: int) -> dict:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the envs)
    except ImportError:
        raise UserError("--vs highway-env needs highway-env: pip install 'vlmrl[bench]'") from None
    config = {
        "simulation_frequency": 15,
        "policy_frequency": 15,
        "action": {"type": "ContinuousAction"},
        "initial_vehicle_count": vehicles,
        "observation": {"type": "Kinematics", "vehicles_count": max(vehicles, 1)},
        "duration": 10_000,
    }
    env = gym.make("intersection-v1", config=config)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    step_s = step_cpu = 0.0
    counted = []
    step: Callable = env.step
    with _progress(steps, "highway-env") as bar:
        for done in range(steps):
            action = rng.uniform(-0.2, 0.2, size=2).astype(np.float32)
            action[0] = 0.3  # keep going forward
            start, start_cpu = time.perf_counter(), time.process_time()
            _, _, terminated, truncated, _ = step(action)
            step_s += time.perf_counter() - start
            step_cpu += time.process_time() - start_cpu
            counted.append(len(env.unwrapped.road.vehicles))
            if terminated or truncated:
                env.reset()
            if done % 100 == 99:
                bar.update(100)
    env.close()
    return {
        "highway_env_steps_per_second": round(steps / step_s, 1),
        "highway_env_ms_per_step": round(1000.0 * step_s / steps, 3),
        "highway_env_cpu_steps_per_second": round(steps / step_cpu, 1),
        "highway_env_mean_vehicles": round(float(np.mean(counted)), 1),
    }
