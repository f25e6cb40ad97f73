"""collector.kind=ray: TorchRL's RayCollector against a local Ray on 2 CPUs (the optional extra psvrl[ray]).

`make test` installs the extra, so these run in CI; without Ray they skip, except the
missing-Ray error, which is then checked for real.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from psvrl.collectors.factory import make_collector, ray_missing_message
from psvrl.config import CollectorConfig, ModelConfig
from psvrl.envs.qt_factory import make_qt_env
from psvrl.modules import make_actor
from psvrl.tasks.qt_servo_schema import QTTaskConfig
from tests.test_train_e2e import TINY, _run

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAS_RAY, reason="ray is not installed: pip install -e '.[ray]' (make test installs it)"
)
TASK = QTTaskConfig(episode_steps=16)
# 2 Ray actors x 4 env copies x 8 steps = 64 frames a batch
CFG = CollectorConfig(kind="ray", num_workers=2, envs_per_worker=4, frames_per_batch=64, total_frames=192)


def _actor():
    torch.set_num_threads(1)
    env = make_qt_env(TASK, num_envs=1)
    return make_actor(ModelConfig(), env.observation_spec["observation"].shape[-1], env.action_spec_unbatched)


def _collect(cfg: CollectorConfig) -> list:
    collector = make_collector(cfg, functools.partial(make_qt_env, TASK), _actor(), seed=3)
    try:
        batches = []
        for batch in collector:
            batches.append(batch)
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    return batches


@needs_ray
def test_ray_collector_batches_and_total_frames_on_local_ray() -> None:
    import ray

    assert not ray.is_initialized()
    batches = _collect(CFG)
    assert len(batches) == 3
    for batch in batches:
        assert tuple(batch.batch_size) == (2, 4, 8)  # actors x env copies x steps
        assert batch.numel() == 64
    assert sum(b.numel() for b in batches) == 192
    # the second batch crosses the 16-step truncation: every copy of every actor ends one episode
    assert int(batches[1]["next", "truncated"].sum()) == 8
    # the two actors run different seeds, so different setpoint schedules and noise
    assert not torch.equal(batches[0]["observation"][0], batches[0]["observation"][1])
    # psvrl started this Ray, so it shut it down
    assert not ray.is_initialized()


@needs_ray
def test_ray_collector_leaves_a_callers_ray_running() -> None:
    import ray

    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    try:
        batches = _collect(CollectorConfig(**{**CFG.__dict__, "total_frames": 64}))
        assert [b.numel() for b in batches] == [64]
        assert ray.is_initialized()
    finally:
        ray.shutdown()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _ray_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    cli = Path(sys.executable).with_name("ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    return subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=timeout, env=env)


@needs_ray
def test_train_attaches_to_a_running_cluster_and_leaves_it_up(tmp_path: Path) -> None:
    """The cluster path of docs/scale_out.md on one machine: a Ray head started by ``ray start``
    (as on a cluster's head node), training attached to it by address, the cluster still up after."""
    address = f"127.0.0.1:{_free_port()}"
    cli = Path(sys.executable).with_name("ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    # --block: the head runs as this child and stops the processes it started on SIGTERM
    head = subprocess.Popen(
        [str(cli), "start", "--head", f"--port={address.split(':')[1]}", "--num-cpus=2", "--block",
         "--include-dashboard=false", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while _ray_cli("status", f"--address={address}").returncode != 0:
            if head.poll() is not None:
                pytest.fail(f"ray start --head exited with {head.returncode}: {head.stderr.read()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the Ray head did not come up in 120 s")
            time.sleep(1)
        run_dir = tmp_path / "run"
        proc = _run(
            "psvrl.train", *TINY, "collector=ray", "collector.num_workers=2", f"collector.ray_address={address}",
            f"hydra.run.dir={run_dir}",
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert json.loads((run_dir / "eval.json").read_text())["frames"] == 512
        # psvrl only detached: the cluster it did not start is still there
        assert head.poll() is None
        assert _ray_cli("status", f"--address={address}").returncode == 0
        # and a later local start (ray_address "") must not attach to this cluster: the local
        # path end to end (its own Ray, started and shut down by psvrl.train)
        local = tmp_path / "local"
        proc = _run("psvrl.train", *TINY, "collector=ray", "collector.num_workers=2", "collector.total_frames=128",
                    f"hydra.run.dir={local}")  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        result = json.loads((local / "eval.json").read_text())
        assert set(result["h1"]) == {"mse", "iae", "vc"} and result["frames"] == 128
        assert "kind: ray" in (local / "config.yaml").read_text()
        assert head.poll() is None  # the cluster it did not start is still up
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait(timeout=30)
        # a head stopped by signal leaves Ray's "current cluster" file behind; drop it if it is ours
        current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if current.is_file() and current.read_text().strip().endswith(address.split(":")[1]):
            current.unlink()


@needs_ray
@pytest.mark.skipif(importlib.util.find_spec("grpc") is not None, reason="Ray Client's grpcio is installed")
def test_ray_client_address_without_grpc_names_the_extra() -> None:
    cfg = CollectorConfig(**{**CFG.__dict__, "ray_address": "ray://127.0.0.1:10001"})
    with pytest.raises(ImportError, match=r"ray_address='ray://127.0.0.1:10001'.*pip install 'ray\[client\]'"):
        make_collector(cfg, functools.partial(make_qt_env, TASK), _actor())


def test_missing_ray_message_names_the_extra() -> None:
    message = ray_missing_message(ModuleNotFoundError("No module named 'ray'"))
    assert "collector.kind=ray" in message and "pip install 'psvrl[ray]'" in message
    assert "No module named 'ray'" in message
    if not HAS_RAY:  # the real failure, where Ray is absent
        with pytest.raises(ImportError, match=r"psvrl\[ray\]"):
            make_collector(CFG, functools.partial(make_qt_env, TASK), _actor())
