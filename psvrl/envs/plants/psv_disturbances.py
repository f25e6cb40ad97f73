"""Ore disturbances of the PSV (§4.4.2): constant grade, ±30 % white noise, or a CSV profile.

A disturbance is called once per plant step with the hour index and the step within the hour
and returns the ore's volume fractions ``[..., 6]`` (and, for a profile with an ``ore_flow``
column, the ore flow ``[...]`` in m^3/s; ``None`` keeps the current flow).

* :class:`ConstantOre`: the nominal grade (or any fixed bitumen mass fraction).
* :class:`WhiteNoiseOre`: the ore's bitumen volume fraction ``alpha_b = alpha_b,nom (1 + a u)``,
  ``u ~ U(-1, 1)``, ``a = 0.3`` ("white noise of magnitude ±30 % of the nominal bitumen content
  in the ore (alpha_b^ore)", §4.4.2: the volume fraction of eq 4.12; the connate water's volume
  fraction is held and solids make up the rest, :func:`~psvrl.envs.plants.psv.ore_fractions_by_volume`).
  In mass terms that is +27 % / -28 % of the nominal 11 wt %. The thesis does not give the
  noise's sample time; ``hold`` sets it: ``"minute"`` (a draw per 1-minute plant iteration:
  the 2.4-minute feed mixer filters it, so an hourly controller sees almost constant ore),
  ``"hour"`` (one draw per control step) or ``"2h"`` (one per 2 h lab sample, §4.3.6).
* :class:`ProfileOre`: a zero-order hold of a CSV profile ``time_h,bitumen_fraction[,ore_flow]``
  read by :func:`load_ore_profile` (bitumen as a mass fraction of the ore, ore flow in m^3/s).
  The value of the last row whose time is <= t applies; the first row must be at time 0.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from psvrl.envs.plants.psv import PSVParams, ore_fractions, ore_fractions_by_volume
from psvrl.files import check_input_file, check_input_size

__all__ = [
    "ORE_HOLDS",
    "BlockOre",
    "ConstantOre",
    "MixedOre",
    "OreProfile",
    "ProfileOre",
    "WhiteNoiseOre",
    "load_ore_profile",
]


class ConstantOre:
    """Constant ore grade (bitumen mass fraction ``bitumen_mass``, default nominal)."""

    def __init__(self, params: PSVParams, bitumen_mass: float | None = None, batch_shape=(), dtype=torch.float64):
        self._fractions = ore_fractions(params, bitumen_mass, dtype=dtype).expand(*batch_shape, 6).clone()

    def __call__(self, hour: int, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self._fractions, None


# hours a white-noise draw holds (None: one plant step); 12h and 24h: an ore that changes by the
# shift or the day (a mine face, a stockpile), persistent enough for a supervisor reading the
# 2-hourly lab sample (§4.3.6) to act on (docs/psv_model.md, "The hierarchy")
ORE_HOLDS = {"minute": None, "hour": 1, "2h": 2, "12h": 12, "24h": 24}


class WhiteNoiseOre:
    """Ore bitumen volume fraction ``alpha_b,nom (1 + amplitude U(-1, 1))``, held per ``hold``.

    Args:
        params: plant parameters (nominal grade and size splits).
        amplitude: relative magnitude (0.3 in §4.4.2).
        seed: seed of this disturbance's own generator (never the global RNG).
        hold: ``"minute"`` (new draw every plant step), ``"hour"`` (one per control step) or
            ``"2h"`` (one per 2 h lab sample, §4.3.6), ``"12h"`` or ``"24h"`` (an ore that
            changes by the shift or the day), counted from hour 0.
        batch_shape: one independent sequence per env copy.
    """

    def __init__(
        self,
        params: PSVParams,
        amplitude: float = 0.3,
        seed: int = 0,
        hold: str = "hour",
        batch_shape=(),
        dtype=torch.float64,
    ) -> None:
        if not 0 <= amplitude < 1:
            raise ValueError(f"amplitude={amplitude!r} must lie in [0, 1)")
        if hold not in ORE_HOLDS:
            raise ValueError(f"hold={hold!r}; allowed: {sorted(ORE_HOLDS)}")
        self.params, self.amplitude, self.hold = params, float(amplitude), hold
        self.batch_shape, self.dtype = torch.Size(batch_shape), dtype
        self.generator = torch.Generator().manual_seed(seed)
        self._last_period, self._value = None, None

    def bitumen_volume(self) -> torch.Tensor:
        """A fresh draw of the bitumen volume fraction ``[*batch_shape]``."""
        u = torch.rand(self.batch_shape, generator=self.generator, dtype=self.dtype) * 2.0 - 1.0
        return self.params.ore_volume_fractions[0] * (1.0 + self.amplitude * u)

    def __call__(self, hour: int, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        hours = ORE_HOLDS[self.hold]
        period = None if hours is None else hour // hours
        if hours is None or self._last_period != period or self._value is None:
            self._value = ore_fractions_by_volume(self.params, self.bitumen_volume(), dtype=self.dtype)
            self._last_period = period
        return self._value, None


class BlockOre:
    """An autocorrelated ore grade: mine blocks of random length, transitions and a slow drift.

    Each copy's ore comes from a sequence of blocks; a block's grade is ``alpha_b,nom (1 +
    amplitude U(-1, 1))`` (the envelope of the thesis's ±30 % noise, §4.4.2), its length
    log-uniform in ``block_hours`` (tens to hundreds of hours), and the feed moves from one block's
    grade to the next linearly over ``transition_hours``. On top, a slow drift: an
    Ornstein-Uhlenbeck process of ``drift_hours`` correlation time and ``drift`` standard deviation
    (relative to the nominal grade). The first block of every copy is entered at a random point
    (its remaining length uniform in its length), so no change is aligned to the episode clock,
    and every copy has its own sequence. All four numbers are assumptions (no source gives block
    statistics for an oil-sands feed; docs/psv_model.md). One value per hour, on the env's clock
    (as :class:`WhiteNoiseOre`), from this disturbance's own generator; it is drawn again from
    the start after a reseed (``_last_period`` None).
    """

    def __init__(
        self,
        params: PSVParams,
        amplitude: float = 0.3,
        seed: int = 0,
        batch_shape=(),
        dtype=torch.float64,
        block_hours: tuple[float, float] = (24.0, 400.0),
        transition_hours: float = 6.0,
        drift: float = 0.03,
        drift_hours: float = 72.0,
    ) -> None:
        if not 0 <= amplitude < 1:
            raise ValueError(f"amplitude={amplitude!r} must lie in [0, 1)")
        if not 1.0 <= block_hours[0] <= block_hours[1]:
            raise ValueError(f"block_hours={block_hours!r} must be (shortest, longest) with 1 <= shortest <= longest")
        if not (transition_hours >= 1.0 and drift >= 0.0 and drift_hours > 0.0):
            raise ValueError("transition_hours >= 1, drift >= 0 and drift_hours > 0 are required")
        self.params, self.amplitude = params, float(amplitude)
        self.block_hours, self.transition_hours = (
            (float(block_hours[0]), float(block_hours[1])),
            float(transition_hours),
        )
        self.drift, self.phi = float(drift), math.exp(-1.0 / float(drift_hours))
        self.batch_shape, self.dtype = torch.Size(batch_shape), dtype
        self.generator = torch.Generator().manual_seed(seed)
        self._last_period, self._value = None, None
        self._state: dict[str, torch.Tensor] = {}

    def _uniform(self) -> torch.Tensor:
        return torch.rand(self.batch_shape, generator=self.generator, dtype=torch.float64)

    def _grade(self) -> torch.Tensor:
        return self.amplitude * (2.0 * self._uniform() - 1.0)

    def _length(self) -> torch.Tensor:
        low, high = self.block_hours
        return torch.exp(math.log(low) + (math.log(high) - math.log(low)) * self._uniform()).round().clamp_min(1.0)

    def _start(self) -> None:
        grade = self._grade()
        normal = torch.randn(self.batch_shape, generator=self.generator, dtype=torch.float64)
        self._state = {
            "grade": grade, "previous": grade.clone(),
            "left": (self._length() * self._uniform()).ceil().clamp_min(1.0),  # a random phase in the first block
            "into": torch.full(self.batch_shape, self.transition_hours, dtype=torch.float64),  # hours into the move
            "drift": self.drift * normal,  # the drift's stationary distribution
        }  # fmt: skip

    def _advance(self) -> None:
        st = self._state
        st["left"] = st["left"] - 1.0
        new = st["left"] <= 0
        if bool(new.any()):
            current = self._relative() - st["drift"]  # where the feed is now: the next move starts there
            st["previous"] = torch.where(new, current, st["previous"])
            st["grade"] = torch.where(new, self._grade(), st["grade"])
            st["left"] = torch.where(new, self._length(), st["left"])
            st["into"] = torch.where(new, torch.zeros_like(st["into"]), st["into"])
        st["into"] = (st["into"] + 1.0).clamp_max(self.transition_hours)
        normal = torch.randn(self.batch_shape, generator=self.generator, dtype=torch.float64)
        st["drift"] = self.phi * st["drift"] + math.sqrt(1.0 - self.phi**2) * self.drift * normal

    def _relative(self) -> torch.Tensor:
        st = self._state
        w = st["into"] / self.transition_hours
        return st["previous"] + (st["grade"] - st["previous"]) * w + st["drift"]

    def relative_grade(self) -> torch.Tensor:
        """The present relative deviation of the ore's bitumen volume fraction from the nominal ``[*batch_shape]``."""
        return self._relative().clamp(-0.45, 0.45)  # a valid ore: bitumen > 0 and below 1 - connate water

    def __call__(self, hour: int, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self._last_period is None or not self._state:
            self._start()
        else:
            for _ in range(max(0, int(hour) - int(self._last_period))):
                self._advance()
        if self._value is None or self._last_period != hour:
            volume = self.params.ore_volume_fractions[0] * (1.0 + self.relative_grade())
            self._value = ore_fractions_by_volume(self.params, volume.to(self.dtype), dtype=self.dtype)
            self._last_period = int(hour)
        return self._value, None

    def state_dict(self) -> dict:
        """The block sequence's state (a resumed run goes on with the same blocks)."""
        return {k: v.clone() for k, v in self._state.items()}

    def load_state_dict(self, state: dict) -> None:
        self._state = {k: v.clone() for k, v in state.items()}


class _Reseed:
    """The ``generator`` of a :class:`MixedOre`: ``manual_seed`` reseeds both ores and the split."""

    def __init__(self, ore: MixedOre) -> None:
        self.ore = ore

    def manual_seed(self, seed: int) -> _Reseed:
        self.ore.reseed(int(seed))
        return self


class MixedOre:
    """Half the copies on :class:`WhiteNoiseOre` (independent draws held per ``hold``), half on
    :class:`BlockOre` (mine blocks, transitions, drift), in the same ±``amplitude`` envelope: the
    supervisor's training mix (the hierarchy issue: trained on a mix, validated on both).

    Copy ``i`` takes the blocks where ``(i + offset) % 2 == 1``, ``offset`` (0 or 1) drawn from
    this ore's own generator at every seed, so a batch of an even size is split evenly and a single
    copy's family is the seed's draw. Each ore keeps its own generator (``seed`` and ``seed + 1``).
    """

    def __init__(
        self, params: PSVParams, amplitude: float = 0.3, seed: int = 0, hold: str = "hour", batch_shape=(),
        dtype=torch.float64,
    ) -> None:  # fmt: skip
        self.batch_shape, self.dtype = torch.Size(batch_shape), dtype
        self.noise = WhiteNoiseOre(params, amplitude, seed=seed, hold=hold, batch_shape=batch_shape, dtype=dtype)
        self.blocks = BlockOre(params, amplitude, seed=seed + 1, batch_shape=batch_shape, dtype=dtype)
        self.generator = _Reseed(self)
        self._cache: tuple | None = None
        self.reseed(int(seed), draw_only=True)

    def reseed(self, seed: int, draw_only: bool = False) -> None:
        """Reseed both ores and draw the split again (``draw_only``: the ores keep their seeds)."""
        if not draw_only:
            self.noise.generator.manual_seed(seed)
            self.blocks.generator.manual_seed(seed + 1)
        split = torch.Generator().manual_seed(seed + 2)
        offset = int(torch.randint(0, 2, (1,), generator=split))
        n = self.batch_shape.numel() if self.batch_shape else 1
        self.on_blocks = ((torch.arange(n) + offset) % 2 == 1).reshape(self.batch_shape)
        self._cache = None

    @property
    def _last_period(self):
        return self.noise._last_period

    @_last_period.setter
    def _last_period(self, value) -> None:
        self.noise._last_period = self.blocks._last_period = value
        self._cache = None

    @property
    def _value(self):
        return None if self._cache is None else self._cache[2]

    @_value.setter
    def _value(self, value) -> None:
        if value is None:
            self.noise._value = self.blocks._value = None
            self._cache = None

    def __call__(self, hour: int, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        drawn, _ = self.noise(hour, step)
        blocks, _ = self.blocks(hour, step)
        if self._cache is None or self._cache[0] is not drawn or self._cache[1] is not blocks:
            value = torch.where(self.on_blocks.unsqueeze(-1), blocks, drawn)
            self._cache = (drawn, blocks, value)
        return self._cache[2], None

    def state_dict(self) -> dict:
        """Both ores' states, their generators and the split (a resumed run goes on with the same
        ore; :mod:`psvrl.resume` saves generators only one level down, so they travel here)."""

        def value(ore):
            return None if ore._value is None else ore._value.clone()

        return {
            "noise": {"last_period": self.noise._last_period, "value": value(self.noise),
                      "generator": self.noise.generator.get_state()},
            "blocks": {"last_period": self.blocks._last_period, "value": value(self.blocks),
                       "state": self.blocks.state_dict(), "generator": self.blocks.generator.get_state()},
            "on_blocks": self.on_blocks.clone(),
        }  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        for ore, saved in ((self.noise, state["noise"]), (self.blocks, state["blocks"])):
            ore._last_period, ore._value = saved["last_period"], saved["value"]
            ore.generator.set_state(saved["generator"])
        self.blocks.load_state_dict(state["blocks"]["state"])
        self.on_blocks = state["on_blocks"].clone()
        self._cache = None


@dataclass(frozen=True)
class OreProfile:
    """A validated ore profile: times (h, strictly increasing from 0), bitumen mass fractions, flows."""

    time_h: tuple[float, ...]
    bitumen_fraction: tuple[float, ...]
    ore_flow: tuple[float, ...] | None = None  # m^3/s

    def at(self, t_h: float) -> tuple[float, float | None]:
        """Zero-order hold: the row with the largest time <= ``t_h``."""
        k = 0
        for i, t in enumerate(self.time_h):
            if t <= t_h:
                k = i
            else:
                break
        return self.bitumen_fraction[k], (None if self.ore_flow is None else self.ore_flow[k])


def load_ore_profile(path: str | Path, max_bitumen: float = 0.5) -> OreProfile:
    """Read and check ``time_h,bitumen_fraction[,ore_flow]``; errors name the file and the line.

    Rules: the header is exactly those names; at least one data row; every value a finite
    number; times strictly increasing, the first 0; bitumen mass fractions in (0, max_bitumen]
    (0.5: richer than any oil sand; it must leave room for connate water and solids); ore
    flows > 0.
    """
    path = Path(path)
    check_input_file(path, "ore profile")
    check_input_size(path, "ore profile")
    with path.open(newline="", encoding="utf-8-sig") as handle:  # a spreadsheet's byte-order mark is fine
        rows = list(csv.reader(handle))
    rows = [(n, r) for n, r in enumerate(rows, start=1) if any(cell.strip() for cell in r)]
    if not rows:
        raise ValueError(
            f"ore profile {path}: the file is empty (expected a header time_h,bitumen_fraction[,ore_flow])"
        )
    header_line, header = rows[0]
    header = [h.strip() for h in header]
    if header not in (["time_h", "bitumen_fraction"], ["time_h", "bitumen_fraction", "ore_flow"]):
        raise ValueError(
            f"ore profile {path}, line {header_line}: header {','.join(header)!r} must be"
            " 'time_h,bitumen_fraction' or 'time_h,bitumen_fraction,ore_flow'"
        )
    if len(rows) < 2:
        raise ValueError(f"ore profile {path}: no data rows after the header")
    times, bitumen, flows = [], [], []
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise ValueError(
                f"ore profile {path}, line {line}: {len(row)} values, expected {len(header)} ({','.join(header)})"
            )
        values = []
        for name, cell in zip(header, row):
            try:
                value = float(cell)
            except ValueError:
                raise ValueError(f"ore profile {path}, line {line}: {name}={cell.strip()!r} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"ore profile {path}, line {line}: {name}={cell.strip()!r} is not finite")
            values.append(value)
        t, b = values[0], values[1]
        if not times and t != 0.0:
            raise ValueError(f"ore profile {path}, line {line}: the first time_h must be 0, got {t!r}")
        if times and t <= times[-1]:
            raise ValueError(f"ore profile {path}, line {line}: time_h={t!r} is not after the previous {times[-1]!r}")
        if not 0.0 < b <= max_bitumen:
            raise ValueError(f"ore profile {path}, line {line}: bitumen_fraction={b!r} must lie in (0, {max_bitumen}]")
        if len(values) == 3 and not values[2] > 0:
            raise ValueError(f"ore profile {path}, line {line}: ore_flow={values[2]!r} must be > 0 (m^3/s)")
        times.append(t)
        bitumen.append(b)
        if len(values) == 3:
            flows.append(values[2])
    return OreProfile(tuple(times), tuple(bitumen), tuple(flows) if flows else None)


class ProfileOre:
    """A profile applied with a zero-order hold at plant-step resolution."""

    def __init__(
        self,
        params: PSVParams,
        profile: OreProfile,
        steps_per_hour: int = 60,
        batch_shape=(),
        dtype=torch.float64,
    ) -> None:
        if profile.bitumen_fraction and max(profile.bitumen_fraction) + params.ore_water_mass >= 1:
            raise ValueError("ore profile: bitumen_fraction + the connate water mass fraction must stay below 1")
        self.params, self.profile, self.steps_per_hour = params, profile, int(steps_per_hour)
        self.batch_shape, self.dtype = torch.Size(batch_shape), dtype

    def __call__(self, hour: int, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, flow = self.profile.at(hour + step / self.steps_per_hour)
        fractions = ore_fractions(self.params, b, dtype=self.dtype).expand(*self.batch_shape, 6)
        if flow is not None:
            flow = torch.full(self.batch_shape, flow, dtype=self.dtype)
        return fractions, flow
