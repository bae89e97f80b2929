"""Settings of a tube design: the paper's parameters (Table I, eqs. 3, 7, 29-31) as a TOML file.

The defaults ship as ``flatmpc/defaults.toml``. A user's file gives only the keys it changes;
every key is validated once, at load, and a wrong one raises :class:`ConfigError` naming the
key, the value and the allowed range.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from flatmpc.errors import ConfigError

# Physical ranges beyond the paper's signs (eqs. 3, 29-31); see the README's "Configuration".
TS_MAX = 1.0  # s: one setpoint a second is already far slower than the attitude loop
G_MAX = 30.0  # m/s^2: three Earth gravities, beyond any planet a Crazyflie flies on
T_MAX_MAX = 100.0  # m/s^2: about 10 g (a Crazyflie 2.1 reaches about 2 g, racing quadcopters ~4 g)
W_MAX = 1.0  # m and m/s per step: a disturbance box larger than the flight arena
WEIGHT_MAX = 1e6  # mu_p, mu_v, mu_r: beyond, Q and R are numerically degenerate
POLE_STEP_MAX = 10.0  # mu_K ts: z = exp(-4 mu_K ts) < 4e-18, far past dead-beat


@dataclass(frozen=True)
class ModelConfig:
    """Model and input limits (eqs. 1-3). ``ts`` s, ``g`` and ``T_max`` m/s^2, ``eps_max`` rad.

    ``drag`` (1/s, per axis x, y, z): linear drag of the flat model ``p'' = v - d p'``
    (:func:`flatmpc.flatness.axis_model`); zero is the paper's double integrator.
    """

    ts: float
    g: float
    T_max: float
    eps_max: float
    drag: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ApproximationConfig:
    """Sampling of the inner approximation ``V_c^in`` (eq. 7): ``s1`` azimuths, ``s2`` radii."""

    s1: int
    s2: int


@dataclass(frozen=True)
class DisturbanceConfig:
    """Half-widths of the box ``W`` (eq. 29), one per state (x, vx, y, vy, z, vz)."""

    w_max: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class TuningConfig:
    """Horizon ``N_p``, pole scale ``mu_K`` (eq. 31) and weights ``mu_p, mu_v, mu_r`` (eq. 30).

    Offset-free action (:mod:`flatmpc.offset_free`): ``offset_free`` switches the disturbance
    observer on, ``observer_gain`` in (0, 1] is its gain per step, and ``d_max (3,)`` (m/s^2) the
    range of the compensation, reserved from ``V_c^in`` next to ``V_c^ref`` (eq. 21b).
    ``recovery_level`` ``rho >= 1``: when the error leaves the previous step's tube by more than
    ``rho`` (``x~_k - x~*_{1|k-1}`` outside ``rho Z``, only possible for a disturbance outside
    ``W``) the recovery law of :mod:`flatmpc.controller` takes over (default 1; 0: never).
    ``state_box`` (m): ``[x_lo, x_hi, y_lo, y_hi, z_lo, z_hi]`` of the position (floor, geofence;
    ``-inf``/``inf`` for an open side), imposed on the nominal plan tightened by ``Z``
    (:func:`flatmpc.mpc.build_condensed`); ``None`` (the default): no box, the paper's problem.
    """

    horizon: int
    mu_K: float
    mu_p: float
    mu_v: float
    mu_r: float
    offset_free: bool = False
    observer_gain: float = 0.2
    d_max: tuple[float, float, float] = (0.2, 0.2, 0.2)
    recovery_level: float = 1.0
    state_box: tuple[float, float, float, float, float, float] | None = None


@dataclass(frozen=True)
class InvariantConfig:
    """Precision epsilon of the mRPI outer approximation (Rakovic et al. 2005)."""

    precision: float


@dataclass(frozen=True)
class ReferenceConfig:
    """Optional explicit ``V_c^ref`` (eq. 20b) as three half-widths, m/s^2; None: from the reference."""

    vref_box: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Config:
    """All settings of one tube design."""

    model: ModelConfig
    approximation: ApproximationConfig
    disturbance: DisturbanceConfig
    tuning: TuningConfig
    invariant: InvariantConfig
    reference: ReferenceConfig

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (TOML/JSON friendly; ``vref_box`` and ``state_box`` omitted when None)."""
        data = asdict(self)
        if data["reference"]["vref_box"] is None:
            data["reference"] = {}
        if data["tuning"]["state_box"] is None:
            del data["tuning"]["state_box"]
        return data


_SECTIONS: dict[str, type] = {
    "model": ModelConfig,
    "approximation": ApproximationConfig,
    "disturbance": DisturbanceConfig,
    "tuning": TuningConfig,
    "invariant": InvariantConfig,
    "reference": ReferenceConfig,
}


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{key} = {value!r}: expected a finite number")
    return float(value)


def _integer(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} = {value!r}: expected an integer")
    return value


def _vector(key: str, value: Any, length: int) -> tuple[float, ...]:
    items = [value] * length if not isinstance(value, list) else value
    if len(items) != length:
        raise ConfigError(f"{key} = {value!r}: expected one number or a list of {length}")
    return tuple(_number(key, item) for item in items)


def _require(key: str, value: Any, ok: bool, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{key} = {value!r} is out of range: {allowed}")


def _state_box(value: Any) -> tuple[float, ...] | None:
    """``tuning.state_box``: six bounds (m), each lower below its upper, +-inf for an open side."""
    if value is None:
        return None
    key = "tuning.state_box"
    if not isinstance(value, list) or len(value) != 6:
        raise ConfigError(f"{key} = {value!r}: expected [x_lo, x_hi, y_lo, y_hi, z_lo, z_hi] (m)")
    for item in value:
        if isinstance(item, bool) or not isinstance(item, int | float) or math.isnan(item):
            raise ConfigError(f"{key} = {value!r}: expected numbers (inf allowed for an open side)")
    box = tuple(float(item) for item in value)
    ordered = all(box[2 * j] < box[2 * j + 1] for j in range(3))
    _require(key, value, ordered, "each lower bound below its upper")
    _require(key, value, any(math.isfinite(b) for b in box), "at least one bound must be finite")
    return box


def _build(raw: dict[str, dict[str, Any]]) -> Config:
    m, a, d, t, i, r = (raw[name] for name in _SECTIONS)
    model = ModelConfig(
        ts=_number("model.ts", m["ts"]),
        g=_number("model.g", m["g"]),
        T_max=_number("model.T_max", m["T_max"]),
        eps_max=_number("model.eps_max", m["eps_max"]),
    )
    _require("model.ts", model.ts, 0 < model.ts <= TS_MAX, f"must be > 0 s and at most {TS_MAX} s")
    _require("model.g", model.g, 0 < model.g <= G_MAX, f"must be > 0 m/s^2 and at most {G_MAX} m/s^2")
    _require(
        "model.T_max",
        model.T_max,
        model.g < model.T_max <= T_MAX_MAX,
        f"must exceed g = {model.g} m/s^2 and be at most {T_MAX_MAX} m/s^2",
    )
    _require("model.eps_max", model.eps_max, 0 < model.eps_max < math.pi / 2, "must lie in (0, pi/2) rad")
    drag = _vector("model.drag", m.get("drag", 0.0), 3)
    _require("model.drag", m.get("drag"), min(drag) >= 0 and max(drag) <= 10, "each in [0, 10] 1/s")
    model = replace(model, drag=drag)  # type: ignore[arg-type]
    approx = ApproximationConfig(
        s1=_integer("approximation.s1", a["s1"]), s2=_integer("approximation.s2", a["s2"])
    )
    _require(
        "approximation.s1",
        approx.s1,
        4 <= approx.s1 <= 200,
        "must be an integer in [4, 200] (N^s1(0, 2 pi) includes both ends: s1 = 3 gives a flat V_c^in)",
    )
    _require("approximation.s2", approx.s2, 3 <= approx.s2 <= 50, "must be an integer in [3, 50]")
    w_max = _vector("disturbance.w_max", d["w_max"], 6)
    _require(
        "disturbance.w_max",
        d["w_max"],
        min(w_max) >= 0 and max(w_max) <= W_MAX,
        f"half-widths must be >= 0 and at most {W_MAX} (m, m/s per step)",
    )
    tuning = TuningConfig(
        horizon=_integer("tuning.horizon", t["horizon"]),
        mu_K=_number("tuning.mu_K", t["mu_K"]),
        mu_p=_number("tuning.mu_p", t["mu_p"]),
        mu_v=_number("tuning.mu_v", t["mu_v"]),
        mu_r=_number("tuning.mu_r", t["mu_r"]),
    )
    _require("tuning.horizon", tuning.horizon, 1 <= tuning.horizon <= 100, "must be in [1, 100]")
    _require(
        "tuning.mu_K",
        tuning.mu_K,
        0 < tuning.mu_K * model.ts <= POLE_STEP_MAX,
        "must be > 0 (the poles -4 mu_K, -5 mu_K of eq. 31 must be negative) and "
        f"at most {POLE_STEP_MAX} / ts = {POLE_STEP_MAX / model.ts:.4g} 1/s (past dead-beat)",
    )
    for key in ("mu_p", "mu_v"):
        value = getattr(tuning, key)
        _require(
            f"tuning.{key}",
            value,
            0 < value <= WEIGHT_MAX,
            f"must be > 0 (Q must be positive definite) and at most {WEIGHT_MAX:g}",
        )
    _require(
        "tuning.mu_r",
        tuning.mu_r,
        0 <= tuning.mu_r <= WEIGHT_MAX,
        f"must be >= 0 (R positive semi-definite) and at most {WEIGHT_MAX:g}",
    )
    offset_free = t.get("offset_free", False)
    if not isinstance(offset_free, bool):
        raise ConfigError(f"tuning.offset_free = {offset_free!r}: expected true or false")
    gain = _number("tuning.observer_gain", t.get("observer_gain", 0.2))
    _require("tuning.observer_gain", gain, 0 < gain <= 1, "must lie in (0, 1]")
    d_max = _vector("tuning.d_max", t.get("d_max", 0.2), 3)
    _require(
        "tuning.d_max",
        t.get("d_max"),
        min(d_max) >= 0 and max(d_max) <= model.T_max,
        f"half-widths must be >= 0 m/s^2 and at most T_max = {model.T_max} m/s^2",
    )
    rho = _number("tuning.recovery_level", t.get("recovery_level", 1.0))
    _require("tuning.recovery_level", rho, rho == 0 or rho >= 1, "must be 0 (off) or >= 1")
    state_box = _state_box(t.get("state_box"))
    tuning = replace(
        tuning,
        offset_free=offset_free,
        observer_gain=gain,
        d_max=d_max,  # type: ignore[arg-type]
        recovery_level=rho,
        state_box=state_box,  # type: ignore[arg-type]
    )
    invariant = InvariantConfig(precision=_number("invariant.precision", i["precision"]))
    _require("invariant.precision", invariant.precision, 1e-9 <= invariant.precision <= 1.0, "in [1e-9, 1]")
    box = r.get("vref_box")
    vref_box = None if box is None else _vector("reference.vref_box", box, 3)
    if vref_box is not None:
        _require(
            "reference.vref_box",
            box,
            min(vref_box) >= 0 and max(vref_box) <= model.T_max,
            f"half-widths must be >= 0 and at most T_max = {model.T_max} m/s^2",
        )
    return Config(
        model=model,
        approximation=approx,
        disturbance=DisturbanceConfig(w_max=w_max),  # type: ignore[arg-type]
        tuning=tuning,
        invariant=invariant,
        reference=ReferenceConfig(vref_box=vref_box),  # type: ignore[arg-type]
    )


def _defaults() -> dict[str, dict[str, Any]]:
    text = resources.files("flatmpc").joinpath("defaults.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def merge(overrides: dict[str, Any], base: dict[str, dict[str, Any]] | None = None) -> Config:
    """Build a validated :class:`Config` from the defaults updated by ``overrides`` (nested dict)."""
    raw = {name: dict(section) for name, section in (base or _defaults()).items()}
    raw.setdefault("reference", {})
    for section, values in overrides.items():
        if section not in _SECTIONS:
            raise ConfigError(f"unknown section [{section}]: expected one of {', '.join(_SECTIONS)}")
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] must be a table of keys, got {values!r}")
        known = {f.name for f in fields(_SECTIONS[section])}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(
                    f"unknown key {section}.{key}: [{section}] takes {', '.join(sorted(known))}"
                )
            raw[section][key] = value
    return _build(raw)


def default_config() -> Config:
    """The paper's configuration (Table I, eq. 29, s1 = 10, s2 = 3)."""
    return merge({})


def load_config(path: str | Path | None) -> Config:
    """Load a user's TOML file over the defaults; ``None`` gives the paper's configuration."""
    if path is None:
        return default_config()
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config {file}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config {file} is not UTF-8 text: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{file} is not valid TOML: {exc}") from None
    return merge(data)
