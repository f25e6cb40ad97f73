"""A TorchRL logger that writes training curves to a Rerun recording.

``python -m psvrl.train logger=rerun`` adds it beside ``metrics.csv`` (which is always
written): ``RUN_DIR/training.rrd`` then holds every scalar the loop logs, on a sequence
timeline (``frames`` by default), one entity per name (``train/return`` ->
``/train/return``). When the logger is shut down it sends a blueprint with one plot per
name, grouped by prefix, so ``rerun RUN_DIR/training.rrd`` opens ready to read.

Example:
    >>> logger = RerunLogger(exp_name="run0", log_dir="runs/run0")   # doctest: +SKIP
    >>> logger.log_scalar("train/return", -812.5, step=6400)         # doctest: +SKIP
    >>> logger.shutdown()                                            # doctest: +SKIP
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import Logger

__all__ = ["RerunLogger"]


class RerunLogger(Logger):
    """Scalars, histograms, videos and hyper-parameters of a run to ``log_dir/file_name``.

    Args:
        exp_name: the experiment's name; the recording id and the name shown in the viewer.
        log_dir: folder of the ``.rrd`` file (created if missing).
        file_name: name of the ``.rrd`` file.
        timeline: name of the sequence timeline that ``step`` is logged on.
        application_id: Rerun application id (recordings of one id share a blueprint).
        flush_tick: seconds the stream gathers rows before writing them as one chunk per
            entity (each chunk costs a few KB of schema, so one per ``log_scalar`` call
            would make the file many times larger); at most this much is lost in a crash.

    A call without ``step`` uses one more than that name's last step (starting at 0).
    The file is written as the run goes (it is a log, not an atomic artefact): a viewer or
    reader sees all that was flushed; :meth:`shutdown` flushes, adds the blueprint and
    closes it.
    """

    def __init__(
        self,
        exp_name: str,
        log_dir: str,
        *,
        file_name: str = "training.rrd",
        timeline: str = "frames",
        application_id: str = "psvrl_training",
        flush_tick: float = 10.0,
    ) -> None:
        self.file_name, self.timeline, self.application_id = file_name, timeline, application_id
        self.flush_tick = float(flush_tick)
        self._last_step: dict[str, int] = {}
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    @property
    def path(self) -> Path:
        return Path(self.log_dir) / self.file_name

    def _create_experiment(self) -> Any:
        import rerun as rr

        self.path.parent.mkdir(parents=True, exist_ok=True)
        rec = rr.RecordingStream(
            self.application_id,
            recording_id=str(self.exp_name),
            send_properties=False,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=self.flush_tick),
        )
        rec.save(self.path)
        rec.send_recording_name(str(self.exp_name))
        return rec

    def _step(self, name: str, step: int | None) -> int:
        step = self._last_step.get(name, -1) + 1 if step is None else int(step)
        self._last_step[name] = step
        return step

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        import rerun as rr

        if self._service_shutdown:
            raise RuntimeError(f"{self!r} is shut down: cannot log {name!r}")
        if isinstance(value, torch.Tensor):
            value = value.item()
        self.experiment.set_time(self.timeline, sequence=self._step(name, step))
        self.experiment.log(f"/{name}", rr.Scalars(float(value)))

    def log_histogram(self, name: str, data: Sequence, **kwargs: Any) -> None:
        """A bar chart of ``np.histogram(data, bins=kwargs.get("bins", 32))`` at ``step``."""
        import rerun as rr

        values = data.detach().cpu().numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
        counts, _ = np.histogram(values.ravel(), bins=int(kwargs.get("bins", 32)))
        self.experiment.set_time(self.timeline, sequence=self._step(name, kwargs.get("step")))
        self.experiment.log(f"/{name}", rr.BarChart(counts))

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs: Any) -> None:
        """Frames ``[T, C, H, W]`` (or ``[B, T, C, H, W]``, first clip) as images on a ``video_frame`` timeline."""
        import rerun as rr

        frames = video.detach().cpu()
        if frames.ndim == 5:
            frames = frames[0]
        if frames.ndim != 4:
            raise ValueError(f"log_video({name!r}): expected [T, C, H, W] or [B, T, C, H, W], got {tuple(video.shape)}")
        if frames.dtype != torch.uint8:
            frames = (frames.float().clamp(0, 1) * 255).to(torch.uint8)
        images = frames.permute(0, 2, 3, 1).numpy()
        self.experiment.set_time(self.timeline, sequence=self._step(name, step))
        for i, image in enumerate(images):
            self.experiment.set_time("video_frame", sequence=i)
            self.experiment.log(f"/{name}", rr.Image(image[..., 0] if image.shape[-1] == 1 else image))
        self.experiment.disable_timeline("video_frame")

    def log_hparams(self, cfg: Any) -> None:
        """The config as a JSON text document at ``/hparams`` (static)."""
        import rerun as rr
        from omegaconf import OmegaConf

        if OmegaConf.is_config(cfg):
            cfg = OmegaConf.to_container(cfg, resolve=True)
        text = "```json\n" + json.dumps(cfg, indent=1, default=str) + "\n```"
        self.experiment.log("/hparams", rr.TextDocument(text, media_type="text/markdown"), static=True)

    def blueprint(self) -> Any:
        """One time-series view per logged scalar name, a column per prefix (``train``, ``eval``)."""
        import rerun.blueprint as rrb

        groups: dict[str, list[str]] = {}
        for name in sorted(self._last_step):
            groups.setdefault(name.split("/")[0], []).append(name)
        columns = [
            rrb.Vertical(*[rrb.TimeSeriesView(origin=f"/{n}", name=n) for n in names], name=prefix)
            for prefix, names in groups.items()
        ]
        body = rrb.Horizontal(*columns) if columns else rrb.TextDocumentView(origin="/hparams")
        return rrb.Blueprint(body, rrb.TimePanel(timeline=self.timeline, state="collapsed"), collapse_panels=False)

    def flush(self, timeout: float | None = None) -> None:
        self.experiment.flush(timeout_sec=60.0 if timeout is None else float(timeout))

    def shutdown(self, timeout: float | None = None) -> None:
        if self._service_shutdown:
            return
        self.experiment.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        self.flush(timeout)
        self.experiment.disconnect()
        self._service_shutdown = True

    def __repr__(self) -> str:
        return f"RerunLogger(exp_name={self.exp_name!r}, path={str(self.path)!r}, timeline={self.timeline!r})"
