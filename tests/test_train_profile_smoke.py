"""Smoke test of ``benchmarks.train_profile`` at toy sizes (asserts structure, never speed)."""

from __future__ import annotations


def test_train_profile_times_every_phase_of_a_tiny_run():
    """``benchmarks.train_profile`` on a two-batch run: every phase timed, the shares add up to the run."""
    from benchmarks.train_profile import PHASES, format_table, profile_run

    res = profile_run(["collector.total_frames=256", "collector.envs_per_worker=2", "task.episode_steps=64",
                       "collector.frames_per_batch=128", "eval_every=1"])  # fmt: skip
    assert res["batches"] == 2 and res["validations"] == 3  # after each batch, and the end's
    assert set(res["phases_s"]) == {*PHASES, "rest of run"}
    assert all(v >= 0 for k, v in res["phases_s"].items() if k != "rest of run")
    assert abs(sum(res["phases_s"].values()) - res["run_s"]) < 1e-6
    assert res["eval"]["episode_return"] < 0
    assert format_table(res).splitlines()[-2].startswith("| **the run** (2 batches, 3 validations)")
