"""The ``flatmpc`` command line: synthesize, generate code, simulate, benchmark and fly.

Every user or environment error (:class:`~flatmpc.errors.FlatmpcError`, a bad option, a file that
cannot be read or written) becomes one line on stderr naming what and why, and exit code 2; ``-v``
adds the traceback. Anything else is a bug and keeps its traceback. ``--json`` prints one strict
JSON object (NaN and infinities as ``null``) and nothing else on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shlex
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from flatmpc import synthesis
from flatmpc.config import load_config
from flatmpc.errors import FlatmpcError, FlightArgumentError, OutputPathError, SimArgumentError
from flatmpc.invariant import Progress
from flatmpc.reference import Reference, by_name
from flatmpc.simulate import DISTURBANCES
from flatmpc.solvers.backend import BACKENDS

if TYPE_CHECKING:
    from firmware_bridge.flight import FlightResult

log = logging.getLogger("flatmpc")

Handler = Callable[[argparse.Namespace], int]


def _progress() -> Progress | None:
    """A one-line progress display of the mRPI search, on a terminal only."""
    if not sys.stderr.isatty():
        return None

    def show(s: int, alpha: float, needed: float) -> None:
        sys.stderr.write(f"\rmRPI: s = {s:4d}, alpha = {alpha:.2e} (need <= {needed:.2e})")
        sys.stderr.flush()

    return show


def _strict(value: Any) -> Any:
    """``value`` with every NaN or infinite float (also numpy's) replaced by None, recursively."""
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if isinstance(value, np.ndarray):
        return _strict(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_json(value: Any) -> None:
    """The one line of ``--json``: strict JSON (RFC 8259: no NaN or Infinity, those become null)."""
    print(json.dumps(_strict(value), allow_nan=False))


def _fmt(M: np.ndarray) -> str:
    return np.array2string(np.asarray(M), precision=4, suppress_small=True, max_line_width=110)


def print_design(design: synthesis.TubeDesign) -> None:
    """Readable summary of a tube design on stdout."""
    d = design
    print(f"Tube design {d.content_hash[:12]}  (synthesized in {d.synthesis_seconds * 1e3:.1f} ms)")
    blocks = [(d.K[i, 2 * i : 2 * i + 2], d.P[2 * i : 2 * i + 2, 2 * i : 2 * i + 2]) for i in range(3)]
    same = all(
        np.allclose(K, blocks[0][0], rtol=1e-12) and np.allclose(P, blocks[0][1], rtol=1e-12)
        for K, P in blocks
    )
    for axis, (K1, P1) in zip("xyz", blocks[:1] if same else blocks, strict=False):
        which = "per axis" if same else f"axis {axis}, drag {d.config.model.drag['xyz'.index(axis)]} 1/s"
        print(f"K ({which}, eq. 31):      {_fmt(K1)}")
        print(f"P* ({which}, eq. 11):\n{_fmt(P1)}")
    print(f"eps_f (eq. 12):            {d.eps_f:.4f}")
    print(f"vol(V_c^in)/vol(V_c):      {d.volume_ratio:.4f}")
    print(
        f"Z half-widths (x, vx):     {_fmt(d.Z_halfwidths[:2])}"
        f"  (mRPI s = {d.mrpi_s}, alpha = {d.mrpi_alpha:.2e})"
    )
    print(
        f"V* rows / Chebyshev radius: {d.V_star.A.shape[0]}"
        f" / {d.margins['V_star_chebyshev_radius']:.4f} m/s^2"
    )
    print("checks:")
    for name, ok in d.checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")


def cmd_synth(args: argparse.Namespace) -> int:
    _writable(args.out)
    config = load_config(args.config)
    if args.ref:
        design = synthesis.design_for(by_name(args.ref, config), config, progress=_progress())
    else:
        design = synthesis.synthesize(config, progress=_progress())
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    if args.out:
        synthesis.save(design, args.out)
    if args.json:
        out: dict[str, Any] = synthesis.summary(design)
        if args.out:
            out["path"] = str(args.out)
        print_json(out)
    else:
        print_design(design)
        if args.out:
            print(f"saved to {args.out}")
    return 0 if design.ok else 1


def design_for(args: argparse.Namespace, reference: Reference) -> synthesis.TubeDesign:
    """The options' design: ``--design FILE``, else :func:`flatmpc.synthesis.design_for` the reference."""
    if getattr(args, "design", None):
        return synthesis.load(args.design)
    return synthesis.design_for(reference, load_config(getattr(args, "config", None)))


def cmd_sim(args: argparse.Namespace) -> int:
    from flatmpc import simulate
    from flatmpc.baselines import make_controller

    config = synthesis.load(args.design).config if args.design else load_config(args.config)
    reference = by_name(args.ref, config)
    design = design_for(args, reference)
    if args.controller != "pd" and not args.force:
        synthesis.require_ok(design)
    if args.trace or args.plot:
        _writable(args.trace, args.plot)
    yaw = simulate.SinusoidalYaw() if args.yaw == "sinusoid" else simulate.ConstantYaw()
    options: dict[str, Any] = {
        "disturbance": args.disturbance,
        "disturbance_scale": args.disturbance_scale,
        "inner_loop_tau": args.inner_loop,
        "plant_drag": args.plant_drag,
        "push": args.push,
        "w_inject": args.w_inject,
        "yaw": yaw,
    }
    if args.runs > MAX_RUNS:
        raise SimArgumentError(f"--runs {args.runs}: at most {MAX_RUNS} episodes in one run")
    if args.runs > 1:
        if args.trace or args.plot:
            raise SimArgumentError("--trace and --plot record one episode: use them without --runs")
        result = simulate.monte_carlo(
            design,
            reference,
            args.runs,
            seed=args.seed,
            backend=args.backend,
            library=args.library,
            controller=args.controller,
            **options,
        )
    else:
        controller = make_controller(
            args.controller, design, reference, backend=args.backend, library=args.library
        )
        episode = simulate.run_episode(controller, seed=args.seed, **options)
        result = simulate.summarize([episode.metrics()])
        if args.plot:
            from flatmpc.plots import write_episode_figures

            result["figures"] = [str(p) for p in write_episode_figures(episode, design, reference, args.plot)]
        if args.trace:
            from flatmpc.calibrate import write_trace

            write_trace(args.trace, episode.t, episode.x, episode.x_ref, episode.v, episode.compensation)
            result["trace"] = str(args.trace)
    result |= {
        "reference": reference.name,
        "controller": args.controller,
        "disturbance": args.disturbance,
        "disturbance_scale": args.disturbance_scale,
        "w_inject": args.w_inject,
        "w_max": list(design.config.disturbance.w_max),
        "push": args.push,
        "offset_free": design.config.tuning.offset_free,
        "model_drag": list(design.config.model.drag),
        "plant_drag": list(design.config.model.drag if args.plant_drag is None else args.plant_drag),
        "inner_loop": args.inner_loop,
        "backend": args.backend,
    }
    if args.json:
        print_json(result)
    else:
        _print_sim(result)
    failed = (
        result["tube_violations"]
        or result["input_violations"]
        or result["solver_failures"]
        or result["floor_crashes"]
    )
    return 1 if failed else 0


def _print_sim(result: dict[str, Any]) -> None:
    print(
        f"{result['reference']}: {result['episodes']} episode(s), controller {result['controller']}, "
        f"disturbance {result['disturbance']} x {result['disturbance_scale']}, push {result['push']} m/s^2, "
        f"backend {result['backend']}"
    )
    print(
        f"  RMS tracking error (footnote 1, mean over x, y, z): {100 * result['rms_axis_mean_m']:.2f} cm "
        f"(worst episode {100 * result['rms_axis_mean_m_max']:.2f} cm), max error "
        f"{100 * result['max_error_m']:.2f} cm"
    )
    tube = "n/a (no tube)" if result["tube_violations"] is None else result["tube_violations"]
    print(
        f"  tube violations (x~_k+1 outside x~*_1|k + Z): {tube}, "
        f"input violations (eq. 3): {result['input_violations']}, "
        f"solver failures: {result['solver_failures']}, floor crashes: {result['floor_crashes']}"
    )
    print(
        f"  realized disturbance: max |w_i|/w_max_i = {result['w_max_ratio']:.3f}, "
        f"outside W on {100 * result['w_outside_fraction']:.1f} % of the steps"
    )
    print(f"  solve time: median {result['solve_us_median']:.1f} us, p99 {result['solve_us_p99']:.1f} us")
    for path in result.get("figures", []):
        print(f"  figure: {path}")
    if "trace" in result:
        print(f"  trace: {result['trace']}")


def cmd_calibrate(args: argparse.Namespace) -> int:
    from flatmpc import calibrate

    loaded = [calibrate.load_steps(path) for path in args.log]
    meta = loaded[0][1]
    if args.design:
        config = synthesis.load(args.design).config
    elif args.config or not meta.get("design_config"):
        config = load_config(args.config)
    else:
        from flatmpc.config import merge

        config = merge(meta["design_config"])
    w = np.vstack([calibrate.realized_w(cols, config.model) for cols, _ in loaded])
    out = calibrate.calibrate(w, config.disturbance.w_max, args.quantile, args.margin)
    if args.out:
        calibrate.write_w_max(args.out, out["w_max_needed"])
        out["out"] = str(args.out)
    if args.json:
        print_json(out)
        return 0
    print(f"{', '.join(args.log)}: realized disturbance w_k over {out['steps']} consecutive steps (eq. 21)")
    print(f"  {'':10s}" + "".join(f"{c:>10s}" for c in out["components"]))
    rows = [("max", out["max"])] + [(f"q {q}", v) for q, v in out["quantiles"].items()]
    rows += [("design W", out["design_w_max"]), ("max / W", out["ratio_to_design"])]
    for name, values in rows:
        print(f"  {name:10s}" + "".join(f"{v:10.4g}" for v in values))
    verdict = "covers" if out["covered"] else "does NOT cover"
    print(f"  the design's W {verdict} them ({100 * out['covered_fraction']:.2f} % of the steps inside W)")
    print(f"  w_max covering the {args.quantile} quantile (x {args.margin}): {out['w_max_needed']}")
    if args.out:
        print(f"  written to {args.out} ([disturbance] w_max)")
    return 0


def cmd_codegen(args: argparse.Namespace) -> int:
    from flatmpc import casadi_codegen, codegen
    from flatmpc.mpc import build_condensed
    from flatmpc.solvers.library import default_out_dir

    _writable(args.out)
    design = synthesis.load(args.design) if args.design else synthesis.synthesize(load_config(args.config))
    qp = build_condensed(design)
    out = Path(args.out) if args.out else default_out_dir(qp, args.solver)
    if args.solver == "casadi":
        casadi_codegen.generate(design, qp, out)
        artifacts = casadi_codegen.build(out, native=args.native)
    else:
        codegen.generate(qp, out, nominal=codegen.nominal_of(design, qp))
        artifacts = codegen.build(out, native=args.native)
    synthesis.save(design, out / "design.json")
    print(
        f"generated and compiled the {args.solver} solver for design {design.content_hash[:12]} "
        f"(n = {qp.n} variables, m = {qp.m} linear constraints + 1 ellipsoid, N = {qp.N})"
    )
    print(f"  static library: {artifacts.static}")
    print(f"  shared library: {artifacts.shared}")
    print(f"  header:         {out / 'flatmpc_solver.h'}")
    return 0


def _print_checks(checks: Sequence[Any], file: Any = None) -> None:
    for c in checks:
        print(f"  {'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}", file=file or sys.stdout)


class _FlightDisplay:
    """What the pilot sees: the pre-flight list before take-off, then a live status line.

    The list goes to stdout (stderr with ``--json``, whose stdout is the one JSON object); the live
    line (rich) only on a terminal and never with ``--json``.
    """

    def __init__(self, json_mode: bool) -> None:
        self.json_mode = json_mode
        self.live: Any = None
        self.flight: Any = None

    def attach(self, flight: Any) -> None:
        self.flight = flight
        flight.on_checks = self.checks

    def checks(self, checks: Sequence[Any]) -> None:
        out = sys.stderr if self.json_mode else sys.stdout
        print("pre-flight checks:", file=out)
        _print_checks(checks, out)
        out.flush()
        if all(c.ok for c in checks) and not self.json_mode and sys.stdout.isatty():
            from rich.live import Live
            from rich.text import Text

            flight = self.flight

            class Status:
                def __rich__(self) -> Text:
                    return Text(flight.status().line())

            self.live = Live(Status(), refresh_per_second=4, transient=True, redirect_stderr=False)
            self.live.start()

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None


def cmd_fly(args: argparse.Namespace) -> int:
    from firmware_bridge import flight
    from firmware_bridge.sim import fly_in_simulation
    from flatmpc.controller import TubeController

    config = synthesis.load(args.design).config if args.design else load_config(args.config)
    reference = by_name(args.ref, config)
    design = design_for(args, reference)
    if not args.force:
        synthesis.require_ok(design)
    controller = TubeController(design, reference, backend=args.backend, library=args.library)
    _writable(args.log)
    display = _FlightDisplay(args.json)
    thrust_options = (args.mass, args.hover_thrust, args.firmware)
    try:
        if args.uri is None:
            if any(o is not None for o in thrust_options):
                raise FlightArgumentError(
                    "--mass, --hover-thrust and --firmware set the thrust map of real "
                    "hardware: use them with --uri"
                )
            drills: dict[str, Any] = {}
            if args.fault or args.disturbance != "none":
                from firmware_bridge.sim.faults import parse_disturbance, parse_fault

                drills = {
                    "faults": [parse_fault(f) for f in args.fault],
                    "disturbance": parse_disturbance(args.disturbance),
                    "seed": args.seed,
                }
            result = fly_in_simulation(
                controller, args.log, on_ready=lambda f, mock, qtm: display.attach(f), **drills
            )
            where = "simulated Crazyflie (mock radio over cflib's UDP driver, fake QTM over qtm-rt)"
        else:
            if args.fault or args.disturbance != "none":
                raise FlightArgumentError("--fault and --disturbance are drills on the mock: drop --uri")
            if not (args.qtm and args.body):
                raise FlightArgumentError("flying real hardware needs --qtm HOST and --body NAME")
            radio = _radio_config(args, controller.design.config.model)
            if not args.arm:
                checks = flight.check_hardware(
                    controller, args.uri, args.qtm, args.body, args.log, radio=radio
                )
                ok = all(c.ok for c in checks)
                if args.json:
                    rows = [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks]
                    print_json({"uri": args.uri, "armed": False, "ok": ok, "checks": rows})
                else:
                    print(f"pre-flight checks on {args.uri} (nothing flown; add --arm to fly):")
                    _print_checks(checks)
                return 0 if ok else 1
            result = flight.fly_hardware(
                controller, args.uri, args.qtm, args.body, args.log, radio=radio, on_ready=display.attach
            )
            where = f"Crazyflie at {args.uri}, body {args.body!r} from QTM {args.qtm}"
    finally:
        display.close()
    out = result.to_json()
    out["safety_events"] = [
        {"event": e["event"], "action": e["action"], "t_s": e["t_s"], "reason": e["reason"]}
        for e in result.safety_events
    ]
    if args.json:
        print_json(out)
    else:
        print("\n".join(flight_report(result, f"flew {reference.name} on the {where}")))
    return 0 if result.outcome == "done" and not result.safety_events else 1


def flight_report(result: FlightResult, title: str) -> list[str]:
    """The lines ``flatmpc fly`` prints after a flight (without ``--json``): outcome, tracking, the
    stream, the honest tube count with whether ``w`` stayed in ``W`` (the tube's premise, eq. 21),
    safety events, the motor stop and the log."""
    lines = [
        f"{title}: outcome {result.outcome}, {result.duration_s:.1f} s",
        f"  RMS position error while tracking: {100 * result.rms_norm_m:.2f} cm",
        f"  setpoints: {result.setpoints_sent} at {result.setpoint_rate_hz:.1f} Hz "
        f"(jitter {result.setpoint_jitter_ms:.2f} ms, max gap {result.setpoint_max_gap_ms:.1f} ms)",
        f"  mocap frame -> setpoint latency: median {result.latency_ms_median:.2f} ms, "
        f"p99 {result.latency_ms_p99:.2f} ms",
    ]
    if result.tube_steps:
        lines.append(
            f"  tube (on the bridge's estimates): {result.tube_violations} violations in "
            f"{result.tube_steps} steps; w outside W on {100 * result.w_outside_fraction:.0f} % of them "
            f"(largest |w_i|/w_max,i {result.w_max_ratio:.2f})"
        )
        if result.w_outside_fraction > 0:
            lines.append(
                "  the tube is guaranteed only for w in W: fit W to logged flights with "
                f"`flatmpc calibrate {shlex.quote(result.log_path)} [MORE LOGS] --margin M --out FILE.toml`"
            )
    for e in result.safety_events:
        lines.append(f"  SAFETY {e['event']} -> {e['action']} at {e['t_s']:.2f} s: {e['reason']}")
    if result.motor_stop is not None:
        m = result.motor_stop
        lines.append(f"  motors stopped at {m['z_m']:.3f} m, vz {m['vz_mps']:.2f} m/s ({m['cause']})")
    if result.log_cut_short:
        lines.append(f"  LOG CUT SHORT: {result.log_cut_short}")
    lines.append(f"  log: {result.log_path}")
    return lines


def cmd_log_plot(args: argparse.Namespace) -> int:
    from firmware_bridge.flightlog import FlightLogError, read_flight_log
    from firmware_bridge.logplot import write_log_figures
    from flatmpc.config import merge
    from flatmpc.errors import ConfigError

    out = Path(args.out) if args.out else Path(args.log).with_suffix("")
    _writable(str(out))
    log = read_flight_log(args.log)
    design_config = log.meta.get("design_config")
    if design_config is not None and not isinstance(design_config, dict):
        raise FlightLogError(f"the sidecar of {args.log}: design_config is not a table of settings")
    try:
        model = merge(design_config).model if design_config else load_config(None).model
    except ConfigError as exc:
        raise FlightLogError(f"the sidecar of {args.log} holds a bad design_config: {exc}") from None
    for path in write_log_figures(log, model, out):
        print(path)
    if not log.complete:
        print(f"note: {args.log} was not closed normally (the flight ended abnormally)", file=sys.stderr)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from flatmpc import bench

    config = load_config(args.config)
    design = synthesis.synthesize(config)
    library = args.library
    solvers = bench.run_benchmark(
        design, library=library, casadi_library=args.casadi_library, trajectories=args.trajectories
    )
    waypoints = by_name("waypoints", config)
    out: dict[str, Any] = solvers | {
        "synthesis": bench.time_synthesis(config),
        "episode_ref1": bench.time_episode(
            synthesis.synthesize(config, V_ref=waypoints.vref_box()), waypoints, library
        ),
    }
    if args.bridge:
        out["bridge"] = _bridge_benchmark(config)
    if args.json:
        print_json(out)
        return 0
    print(
        f"Nominal MPC solve (eqs. 22-23) on {out['states']} closed-loop states "
        f"(ellipsoid active on {out['ellipsoid_active']}); workspace {out['workspace_bytes']} bytes"
    )
    print(
        f"  {'solver':20s} {'median us':>10s} {'p99 us':>10s} {'C median':>9s} {'C p99':>9s} {'wrong':>6s} "
        f"{'x codegen_warm':>15s} {'x faster than paper':>20s}"
    )
    for name, r in out["solvers"].items():
        c_side = f"{r['c_median_us']:9.2f} {r['c_p99_us']:9.1f}" if "c_median_us" in r else f"{'':9s} {'':9s}"
        print(
            f"  {name:20s} {r['median_us']:10.1f} {r['p99_us']:10.1f} {c_side} {r['wrong']:6d} "
            f"{r['ratio_to_codegen_warm']:15.1f} {r['speedup_vs_paper']:20.1f}"
        )
    print(
        f"  wrong: status or first input (beyond {out['v0_tol']:g} m/s^2) against the KKT-certified "
        f"arbiter; {out['uncertified']} state(s) uncertified"
    )
    syn, ep = out["synthesis"], out["episode_ref1"]
    print(f"Offline synthesis (paper config): median {1e3 * syn['median_s']:.1f} ms")
    print(
        f"One {ep['simulated_s']:.0f} s Ref. 1 episode ({ep['steps']} steps, generated solver): "
        f"median {1e3 * ep['median_s']:.1f} ms"
    )
    if args.bridge:
        b = out["bridge"]
        print(
            f"Bridge (simulated flight, {b['setpoints_sent']} setpoints): mocap frame -> setpoint "
            f"median {b['latency_ms_median']:.2f} ms, p99 {b['latency_ms_p99']:.2f} ms; "
            f"rate {b['setpoint_rate_hz']:.1f} Hz, jitter {b['setpoint_jitter_ms']:.2f} ms"
        )
    return 0


def _bridge_benchmark(config: Any) -> dict[str, Any]:
    """A short simulated flight (quarter circle) through the real bridge: latency, rate, jitter."""
    import tempfile

    from firmware_bridge.flight import FlightConfig
    from firmware_bridge.sim import fly_in_simulation
    from flatmpc.controller import TubeController
    from flatmpc.reference import circle

    ref = circle(config, laps=0.25, ramp=2.0)
    controller = TubeController(synthesis.synthesize(config, V_ref=ref.vref_box()), ref)
    with tempfile.TemporaryDirectory() as tmp:
        result = fly_in_simulation(controller, tmp, FlightConfig(takeoff_s=1.5, settle_s=0.3, land_s=1.5))
    keys = (
        "latency_ms_median",
        "latency_ms_p99",
        "setpoint_rate_hz",
        "setpoint_jitter_ms",
        "setpoint_max_gap_ms",
        "setpoints_sent",
    )
    return {k: getattr(result, k) for k in keys}


def _radio_config(args: argparse.Namespace, model: Any) -> Any:
    """The link settings with the thrust map of ``--mass``, ``--hover-thrust``, ``--firmware``;
    refused (one line, exit 2) when it cannot fly the design (the pre-flight's thrust checks)."""
    from firmware_bridge.preflight import thrust_checks
    from firmware_bridge.radio import RadioConfig
    from firmware_bridge.wire import CF_MASS_KG, FirmwareThrust, Propellers, ThrustMap

    mass = CF_MASS_KG if args.mass is None else args.mass
    try:
        if args.hover_thrust is not None:
            thrust_map = ThrustMap.from_hover(args.hover_thrust, mass, model.g)
        else:
            firmware = FirmwareThrust(args.firmware or "2025.12.1")
            thrust_map = ThrustMap.for_firmware(firmware, mass, Propellers(args.propellers))
    except ValueError as exc:
        raise FlightArgumentError(f"thrust map: {exc}") from None
    failed = [c for c in thrust_checks(thrust_map, model) if not c.ok]
    if failed:
        raise FlightArgumentError(
            f"thrust map (mass {thrust_map.mass_kg * 1e3:.1f} g, {thrust_map.newton_per_unit:.4e} N per "
            "unit) cannot fly the design: " + "; ".join(f"{c.name}: {c.detail}" for c in failed)
        )
    line = (
        f"thrust map: mass {thrust_map.mass_kg * 1e3:.1f} g, {thrust_map.newton_per_unit:.4e} N per unit "
        f"(hover at {thrust_map.to_u16(model.g)})"
    )
    if args.json:  # stdout is the one JSON object; stderr is for errors
        log.info(line)
    else:
        print(line)
    return RadioConfig(thrust_map=thrust_map)


def _number(text: str, low: float, low_ok: bool, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value < low or (value == low and not low_ok):
        raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
    return value


def _nonnegative(text: str) -> float:
    """A finite number >= 0."""
    return _number(text, 0.0, True, "a finite number >= 0")


def _positive(text: str) -> float:
    """A finite number > 0."""
    return _number(text, 0.0, False, "a finite number > 0")


def _tau(text: str) -> float | None:
    """``--inner-loop TAU``: a finite time constant >= 0 s; 0 is no lag (the same as omitting it)."""
    tau = _number(text, 0.0, True, "a finite time constant >= 0 s (0: no lag)")
    return None if tau == 0.0 else tau


def _integer(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= {low}")
    return value


def _count(text: str) -> int:
    """A positive integer (episodes, trajectories)."""
    return _integer(text, 1)


def _seed(text: str) -> int:
    """A non-negative integer (numpy's seeds)."""
    return _integer(text, 0)


def _writable(*paths: str | None) -> None:
    """Refuse, before the work, an output whose nearest existing folder is not a folder or is
    unwritable (a missing folder to be created is fine; a write that still fails is an OSError)."""
    for path in paths:
        if path is None:
            continue
        out = Path(path)
        parent = out if out.is_dir() else out.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent  # a folder to be created: its nearest existing ancestor
        if not parent.is_dir():
            raise OutputPathError(f"cannot write {out}: {parent} is not a folder")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputPathError(f"cannot write {out}: {parent} is not writable")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``flatmpc sim: error: ...``), exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _w_box(text: str) -> list[float]:
    """``W`` or six comma-separated half-widths, each >= 0 (m, m/s)."""
    try:
        values = [float(item) for item in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or six numbers") from None
    values = values * 6 if len(values) == 1 else values
    if len(values) != 6 or not all(0.0 <= v < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or six finite numbers >= 0")
    return values


def _drag(text: str) -> tuple[float, float, float]:
    """``DX,DY,DZ`` (or one value for all three), each >= 0, 1/s."""
    try:
        values = [float(item) for item in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected DX,DY,DZ (numbers, 1/s)") from None
    values = values * 3 if len(values) == 1 else values
    if len(values) != 3 or not all(0.0 <= v < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or three finite numbers >= 0")
    return values[0], values[1], values[2]


FORCE_HELP = "run a design whose own checks (Propositions 1-2) fail; without it such a design is refused"
MAX_RUNS = 100_000


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="flatmpc", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, and tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("synth", help="offline tube synthesis (Section III-B)")
    p.add_argument("--config", help="TOML file with the keys to change (default: the paper's values)")
    p.add_argument(
        "--ref",
        help="waypoints | circle | FILE.csv: design for this reference's V_c^ref (eq. 20b); "
        "default: [reference] vref_box, or hover",
    )
    p.add_argument("--out", help="write the TubeDesign JSON here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("codegen", help="generate the C solver with CasADi and compile it with gcc")
    p.add_argument("--design", help="TubeDesign JSON (default: the config's design)")
    p.add_argument("--config", help="TOML config when no --design is given (default: the paper's)")
    p.add_argument(
        "--solver",
        choices=("flatmpc", "casadi"),
        default="flatmpc",
        help="flatmpc: our exact core (default); casadi: the whole solver generated by CasADi",
    )
    p.add_argument(
        "--out",
        help="build folder (default codegen/build[-casadi] in a source checkout, "
        "else the per-user folder $XDG_CACHE_HOME/flatmpc/<fingerprint>)",
    )
    p.add_argument("--native", action="store_true", help="compile with -march=native")
    p.set_defaults(func=cmd_codegen)

    p = sub.add_parser("sim", help="closed-loop simulation of Algorithm 1 on the nonlinear plant")
    p.add_argument("--design", help="TubeDesign JSON (default: synthesize for the reference)")
    p.add_argument("--config", help="TOML config for the synthesis when no --design is given")
    p.add_argument("--ref", default="circle", help="waypoints | circle | FILE.csv (default circle)")
    p.add_argument("--disturbance", choices=DISTURBANCES, default="uniform")
    p.add_argument(
        "--disturbance-scale",
        type=_nonnegative,
        default=1.0,
        metavar="S",
        help="draw the injected w in S W (default 1; the guarantee covers S <= 1)",
    )
    p.add_argument(
        "--w-inject",
        type=_w_box,
        default=None,
        metavar="W[,W x5]",
        help="draw the injected w in this box (one or six half-widths, m and m/s) instead of the design's W",
    )
    p.add_argument(
        "--runs",
        type=_count,
        default=1,
        help=f"Monte Carlo episodes (parallel processes), 1 to {MAX_RUNS}",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of the first episode (>= 0; then +1 each)")
    p.add_argument(
        "--inner-loop",
        type=_tau,
        default=None,
        metavar="TAU",
        help="first-order attitude/thrust response with time constant TAU >= 0 s (0: none, the default)",
    )
    p.add_argument(
        "--plant-drag",
        type=_drag,
        default=None,
        metavar="DX,DY,DZ",
        help="the plant's own linear drag, 1/s (default: the model's [model] drag)",
    )
    p.add_argument(
        "--yaw",
        choices=("constant", "sinusoid"),
        default="constant",
        help="yaw profile measured by the controller: 0, or 0.5 sin(2 pi t / 10 s) rad",
    )
    p.add_argument(
        "--controller",
        choices=("tube", "nominal", "pd"),
        default="tube",
        help="tube MPC (Algorithm 1), the nominal MPC without tube, or the saturated PD of [11]",
    )
    p.add_argument(
        "--push",
        type=_nonnegative,
        default=0.0,
        metavar="B",
        help="random world-frame accelerations |a_i| <= B m/s^2, redrawn every ts (default 0)",
    )
    p.add_argument("--backend", choices=BACKENDS, default="codegen")
    p.add_argument(
        "--library",
        metavar="DIR",
        help="generated solver build folder (default: found by fingerprint, else built for the design)",
    )
    p.add_argument("--plot", metavar="DIR", help="write Figs. 2, 3, 5-8 as PNG files (single run)")
    p.add_argument("--trace", metavar="FILE.csv", help="write the episode's steps for flatmpc calibrate")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("calibrate", help="W from data: the realized disturbance of a flight log or sim trace")
    p.add_argument(
        "log", nargs="+", help="flight log CSV(s) of flatmpc fly, or trace(s) of flatmpc sim --trace"
    )
    p.add_argument(
        "--quantile",
        type=float,
        default=1.0,
        metavar="Q",
        help="cover this quantile of |w_i| (default 1: max)",
    )
    p.add_argument(
        "--margin",
        type=float,
        default=1.0,
        metavar="M",
        help="multiply the covering box by M >= 1 (default 1)",
    )
    p.add_argument("--design", help="TubeDesign JSON whose model and W to use")
    p.add_argument(
        "--config", help="TOML config whose model and W to use (default: the log's, else the paper's)"
    )
    p.add_argument("--out", metavar="FILE.toml", help="write [disturbance] w_max into this config file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("bench", help="benchmarks side by side: solvers, synthesis, one episode")
    p.add_argument("--config", help="TOML config (default: the paper's)")
    p.add_argument("--library", help="build folder of our generated solver (default: resolved, else built)")
    p.add_argument("--casadi-library", help="build folder of CasADi's generated solver (default: likewise)")
    p.add_argument("--trajectories", type=_count, default=20, help="closed-loop runs of 30 states each")
    p.add_argument(
        "--bridge",
        action="store_true",
        help="also fly a short simulated flight: mocap-to-setpoint latency, rate, jitter",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("fly", help="fly Algorithm 1 through the Crazyflie bridge (simulated without --uri)")
    p.add_argument("--uri", help="Crazyflie URI, e.g. radio://0/80/2M/E7E7E7E7E7 (default: the mock radio)")
    p.add_argument("--qtm", metavar="HOST", help="Qualisys QTM host (real hardware)")
    p.add_argument("--body", metavar="NAME", help="QTM 6-DoF body of the drone (real hardware)")
    p.add_argument("--arm", action="store_true", help="really fly the hardware (else: checks only)")
    p.add_argument("--mass", type=_positive, help="weighed mass with battery and markers, kg (default 0.029)")
    p.add_argument(
        "--firmware",
        choices=("2025.12.1", "2025.09", "2025.02"),
        help="thrust constant of this firmware generation: 2025.12.1 and newer (default), "
        "2025.09 to 2025.12, or up to 2025.02",
    )
    p.add_argument(
        "--propellers",
        choices=("2.1+", "legacy", "thrust-upgrade"),
        default="2.1+",
        help="the propeller setup the firmware was built for (the thrust upgrade kit has its own constant)",
    )
    p.add_argument(
        "--hover-thrust",
        type=_positive,
        metavar="U16",
        help="calibrated thrust field that hovers (overrides --firmware)",
    )
    p.add_argument("--design", help="TubeDesign JSON (default: synthesize for the reference)")
    p.add_argument("--config", help="TOML config for the synthesis when no --design is given")
    p.add_argument("--ref", default="circle", help="waypoints | circle | FILE.csv (default circle)")
    p.add_argument("--backend", choices=BACKENDS, default="codegen")
    p.add_argument(
        "--library",
        metavar="DIR",
        help="generated solver build folder (default: $FLATMPC_LIBRARY, ./codegen/build, user folder)",
    )
    p.add_argument("--log", default="flight_logs", metavar="DIR", help="flight log folder")
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@SECONDS[:DURATION]",
        help="fault drill on the mock, repeatable: mocap-loss, low-battery, stall (needs DURATION), "
        "radio-loss, sigint, fence; SECONDS from the take-off",
    )
    p.add_argument(
        "--disturbance",
        choices=DISTURBANCES,
        default="none",
        help="per-step disturbance w in W on the mock (default none)",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of the mock's disturbance (>= 0)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("log", help="flight logs")
    log_sub = p.add_subparsers(dest="log_command", required=True)
    q = log_sub.add_parser("plot", help="draw a flight log written by `flatmpc fly`")
    q.add_argument("log", help="the log's CSV file")
    q.add_argument("--out", metavar="DIR", help="figure folder (default: beside the log)")
    q.set_defaults(func=cmd_log_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("cflib.crazyflie.toccache").setLevel(logging.ERROR)  # no TOC cache wanted
    if not args.verbose:  # our own errors say what cflib and qtm-rt log (with tracebacks), in one line
        for name in ("cflib", "qtm_rt"):
            logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    func: Handler = args.func
    try:
        return func(args)
    except (FlatmpcError, OSError) as exc:
        if args.verbose:
            traceback.print_exc()
        print(f"flatmpc {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        done = f": {exc}" if str(exc) else ""
        print(f"flatmpc {args.command}: interrupted{done}", file=sys.stderr)
        return 130


def _one_line(exc: BaseException) -> str:
    """The error's message on one line; an OSError says which file and why (``strerror``)."""
    if isinstance(exc, OSError) and not isinstance(exc, FlatmpcError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        text = f"{where}{exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


if __name__ == "__main__":
    sys.exit(main())
