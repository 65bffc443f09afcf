"""Where a suite's runs execute: local worker threads `jobs` at a time, or Ray tasks of CPUS_PER_RUN CPUs.

Both run `execute_run` for each run that is not done, call `heartbeat` as they go (forced whenever a run
ends) and return True when the suite was interrupted. A first Ctrl-C makes every run checkpoint and stop;
a second stops them at once.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

from vlmrl.core.errors import UserError
from vlmrl.core.machine import usable_cpus
from vlmrl.experiment.execute import Echo, echo_stderr, execute_run
from vlmrl.experiment.plan import Plan, RunSpec
from vlmrl.experiment.supervise import POLL_S, StopFlag

CPUS_PER_RUN = 2  # the learner; beside it the reward labeller and the cpu profile's collection worker
WAIT_S = 4 * POLL_S  # how long the driver waits for a run to end before its heartbeat
STOPPING = "vlmrl experiment: stopping: each run saves a checkpoint (Ctrl-C again to stop at once)"

Heartbeat = Callable[..., None]  # heartbeat(force=False): save suite.json (when due, or now if forced)


def default_jobs() -> int:
    """Runs at a time on this machine: the CPUs this process may use / CPUS_PER_RUN."""
    return max(1, usable_cpus() // CPUS_PER_RUN)


def run_local(plan: Plan, todo: list[RunSpec], jobs: int, echo: Echo, heartbeat: Heartbeat) -> bool:
    """Run `todo` in `jobs` worker threads (each supervising its run's subprocesses); True if interrupted."""
    stop = StopFlag()
    interrupted = False
    with ThreadPoolExecutor(max_workers=max(1, jobs), thread_name_prefix="run") as pool:
        futures = {pool.submit(execute_run, plan.out, run, plan.budget, stop, echo): run for run in todo}
        pending = set(futures)
        while pending:
            try:
                done, pending = wait(pending, timeout=WAIT_S, return_when=FIRST_COMPLETED)
                for future in done:
                    if not future.cancelled() and future.exception() is not None:
                        error = future.exception()
                        echo(f"{futures[future].name}: {type(error).__name__}: {error}")
                heartbeat(force=bool(done))
            except KeyboardInterrupt:
                interrupted = True
                stop.level += 1
                for future in pending:
                    future.cancel()
                if stop.level == 1:
                    echo(STOPPING)
    return interrupted


def run_ray(plan: Plan, todo: list[RunSpec], address: str, echo: Echo, heartbeat: Heartbeat) -> bool:
    """Run `todo` as Ray tasks at `address` ("auto": the running cluster, else a local one); True if
    interrupted. A cancelled task forwards the interrupt to its subprocess, which checkpoints."""
    import ray

    if not ray.is_initialized():
        try:
            ray.init(address=None if address == "auto" else address, log_to_driver=True)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise UserError(f"--ray {address}: cannot reach a Ray cluster ({exc})") from None
    task = ray.remote(num_cpus=CPUS_PER_RUN, max_retries=1)(execute_run)
    refs = {task.remote(plan.out, run, plan.budget, None, echo_stderr): run for run in todo}
    pending = list(refs)
    interrupted = False
    cancels = 0
    while pending:
        try:
            ready, pending = ray.wait(pending, num_returns=1, timeout=WAIT_S)
            for ref in ready:
                try:
                    ray.get(ref)
                except (ray.exceptions.TaskCancelledError, KeyboardInterrupt):
                    pass
                except ray.exceptions.RayError as exc:
                    echo(f"{refs[ref].name}: {type(exc).__name__}: {str(exc).splitlines()[0]}")
            heartbeat(force=bool(ready))
        except KeyboardInterrupt:
            interrupted = True
            cancels += 1
            if cancels == 1:
                echo(STOPPING)
            for ref in pending:
                ray.cancel(ref, force=cancels > 2)
    return interrupted
