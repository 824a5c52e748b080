"""Run a sweep's tasks: one after another, on a local process pool (default), or on Ray.

The same ``run_task`` serves all three; results come back in task order. Ray is an optional
extra (``pip install vertip[ray]``): ``address="local"`` starts a private local instance with
``num_cpus`` workers, ``"auto"`` joins the cluster this machine belongs to (a local instance if
there is none), anything else is a cluster address (``ray://host:10001`` or ``host:6379``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

from vertip.core.errors import ConfigError, DeviceError

from .spec import SweepTask
from .tasks import run_task


@dataclass(frozen=True)
class SweepResult:
    """Result rows of a sweep and how it ran: engine, workers, wall time and start-up time (s)."""

    rows: list[dict[str, Any]]
    engine: str  # "serial" | "local:N" | "ray:<address>"
    wall_s: float  # running the tasks (Ray: after the instance is up)
    workers: int
    startup_s: float = 0.0  # Ray: ray.init (start or join)


def run_serial(tasks: Sequence[SweepTask], fn: Callable = run_task) -> SweepResult:
    """Run the tasks one after another in this process."""
    t0 = time.perf_counter()
    rows = [fn(t) for t in tasks]
    return SweepResult(rows, "serial", time.perf_counter() - t0, 1)


def run_local(tasks: Sequence[SweepTask], workers: int, fn: Callable = run_task) -> SweepResult:
    """Run the tasks on ``workers`` local processes. Raises ConfigError for ``workers`` < 1."""
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        return run_serial(tasks, fn)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers) as ex:
        rows = list(ex.map(fn, tasks, chunksize=1))
    return SweepResult(rows, f"local:{workers}", time.perf_counter() - t0, workers)


def _ray_init(address: str, num_cpus: int | None, attempts: int = 3):
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'vertip[ray]'") from None
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address == "local":
        kw["num_cpus"] = num_cpus
    elif address != "auto":
        kw["address"] = address
    last = None
    for _ in range(attempts):  # a loaded machine can miss Ray's fixed agent start-up deadline once
        try:
            if address == "auto":
                try:
                    return ray, ray.init(address="auto", **kw)
                except ConnectionError:
                    return ray, ray.init(num_cpus=num_cpus, **kw)
            return ray, ray.init(**kw)
        except ConnectionError:
            raise DeviceError(
                f"no Ray cluster at {address!r}: start one (ray start --head) or use --ray local"
            ) from None
        except Exception as exc:  # Ray raises plain Exception on a node start-up timeout
            last = exc
            ray.shutdown()
    raise DeviceError(f"Ray did not start: {last}")


def run_ray(
    tasks: Sequence[SweepTask], address: str = "local", *, num_cpus: int | None = None, fn: Callable = run_task
) -> SweepResult:
    """Tasks as Ray remote functions (1 CPU each). ``ray.shutdown()`` at the end disconnects; it
    stops only a local instance this call started, never a cluster it joined."""
    t_init = time.perf_counter()
    ray, ctx = _ray_init(address, num_cpus)
    startup = time.perf_counter() - t_init
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        remote = ray.remote(num_cpus=1)(fn)
        t0 = time.perf_counter()
        rows = ray.get([remote.remote(t) for t in tasks])
        wall = time.perf_counter() - t0
    finally:
        ray.shutdown()
    return SweepResult(list(rows), f"ray:{address}", wall, cpus, startup)
