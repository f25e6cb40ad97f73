"""One factory for the experience collectors of §3.2.3's workers.

``kind="single"``: TorchRL's in-process :class:`~torchrl.collectors.Collector` over one
batched env of ``envs_per_worker`` copies. ``"multi_sync"`` / ``"multi_async"``:
``num_workers`` spawned processes, each with its own batched env (its own seed, so its own
setpoint schedules, noise and plant spread), gathered synchronously (A2C) or as they come
(A3C-like; each frame carries the ``policy_version`` of the weights that sampled it, the
number of weight updates its worker had received). ``"ray"``: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`,
``num_workers`` Ray actors (on this machine or across a cluster, ``collector.ray_address``),
each an in-process collector over its own batched env, gathered synchronously; needs the
optional extra ``pip install psvrl[ray]`` (docs/scale_out.md). Collectors receive env
*constructors*, never env instances.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from torch import nn
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

from psvrl.config import cfg_value

__all__ = ["COLLECTORS", "make_collector", "ray_missing_message"]

COLLECTORS = ("single", "multi_sync", "multi_async", "ray")


def ray_missing_message(err: BaseException | None = None) -> str:
    """The error text for ``collector.kind=ray`` when Ray is not installed."""
    why = f" ({err})" if err is not None else ""
    return (
        f"collector.kind=ray needs Ray, which is not installed{why}. Install psvrl's optional "
        "extra: pip install 'psvrl[ray]' (in a checkout: pip install -e '.[ray]'), or pick "
        "collector.kind=single, multi_sync or multi_async"
    )


def _make_ray_collector(collector: Any, env_fns: list[Callable[..., Any]], policy: nn.Module, common: dict):
    """A synchronous RayCollector over one Ray actor per env constructor.

    ``collector.ray_address`` "" starts a local Ray with ``num_workers`` CPUs unless this
    process is already attached to one; "auto" or "ray://host:port" attaches to an existing
    cluster. The collector's Ray lease shuts Ray down (or detaches from the cluster) when the
    collector shuts down, only if the collector started it; a Ray the caller had already
    initialised is left running.
    """
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError(ray_missing_message(err)) from err
    from torchrl.collectors.distributed import RayCollector

    # configs saved before the field existed have no ray_address: start a local Ray
    address = str(cfg_value(collector, "ray_address", "") or "")
    if address.startswith("ray://"):
        import importlib.util

        if importlib.util.find_spec("grpc") is None:
            raise ImportError(
                f"collector.ray_address={address!r} attaches through Ray Client, which needs grpcio: "
                "pip install 'ray[client]' (same Ray version as the cluster), or run on a node of the "
                "cluster with collector.ray_address=auto"
            )
    # "local" (not None): never attach to a cluster that Ray's own lookup (RAY_ADDRESS, the
    # ray_current_cluster file that a `ray start --block` head leaves behind) happens to find
    init = {"address": address or "local", "log_to_driver": False, "include_dashboard": False}
    if not address:
        init["num_cpus"] = len(env_fns)  # one CPU for each collector actor
    ray_collector = RayCollector(
        env_fns,
        policy,
        collector_class=Collector,
        collector_kwargs={"auto_register_policy_transforms": False},
        num_collectors=len(env_fns),
        sync=True,
        ray_init_config=init,
        frames_per_batch=common["frames_per_batch"],
        total_frames=common["total_frames"],
        trust_policy=common["trust_policy"],
    )
    # set the weight sync up before the first batch (the actors start from these weights)
    ray_collector.update_policy_weights_()
    return ray_collector


def make_collector(
    collector: Any,
    make_env: Callable[..., Any],
    policy: nn.Module,
    *,
    seed: int = 0,
    total_frames: int | None = None,
):
    """Build the collector named by ``collector.kind``.

    Args:
        collector: a ``CollectorConfig``.
        make_env: ``make_env(num_envs=..., seed=...)`` returning a batched env; must be
            picklable (a module-level function or a ``functools.partial`` of one).
        policy: the acting policy (the actor).
        seed: base seed; worker ``i`` uses ``seed + 1000 * i``.
        total_frames: overrides ``collector.total_frames``.
    """
    kind = cfg_value(collector, "kind")
    workers = int(cfg_value(collector, "num_workers"))
    per_worker = int(cfg_value(collector, "envs_per_worker"))
    frames = int(cfg_value(collector, "frames_per_batch"))
    total = int(total_frames if total_frames is not None else cfg_value(collector, "total_frames"))
    if kind not in COLLECTORS:
        raise ValueError(f"collector.kind={kind!r}; allowed: {list(COLLECTORS)}")
    if workers < 1 or per_worker < 1:
        raise ValueError(f"collector.num_workers={workers} and envs_per_worker={per_worker} must be >= 1")
    if kind == "single" and workers != 1:
        raise ValueError(
            f"collector.kind='single' runs in-process with one worker, got num_workers={workers}; "
            "use collector.kind=multi_sync or multi_async for several workers"
        )
    envs_total = workers * per_worker
    if frames < envs_total or frames % envs_total:
        raise ValueError(
            f"collector.frames_per_batch={frames} must be a positive multiple of num_workers x "
            f"envs_per_worker = {envs_total} (every env copy steps the same number of times)"
        )
    # The policies here need no extra env transforms: opt out of torchrl 0.15's auto-registration.
    common = {
        "frames_per_batch": frames,
        "total_frames": total,
        "trust_policy": True,
        "auto_register_policy_transforms": False,
    }
    if kind == "single":
        env_fn = functools.partial(make_env, num_envs=per_worker, seed=seed)
        return Collector(env_fn, policy, **common)
    env_fns = [functools.partial(make_env, num_envs=per_worker, seed=seed + 1000 * i) for i in range(workers)]
    if kind == "ray":
        return _make_ray_collector(collector, env_fns, policy, common)
    cls = MultiSyncCollector if kind == "multi_sync" else MultiAsyncCollector
    if kind == "multi_async":
        common["frames_per_batch"] = frames // workers  # each worker's batch arrives on its own
        # tag every frame with the weight version that sampled it: the learner compares it with
        # its own to weigh stale frames (psvrl.objectives, algo.stale_correction)
        common["track_policy_version"] = True
    return cls(env_fns, policy, num_threads=1, **common)
