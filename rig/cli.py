"""The ``rig`` command.

Exit codes: 0 ok, 1 failure, 2 usage or configuration error. Errors print one line and a hint;
``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.errors import ConfigError, RigError

if TYPE_CHECKING:
    from rig.summary import SummaryTracker

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # argparse exits 2 on usage errors, as we want
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"rig: error: {message}\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="PATH",
        help="rig configuration (default: ./rig.toml, else the built-in defaults)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rig", description="flowrig: quadrotor attitude test stand")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("sim", help="dry run: the simulated stand with device twins")
    _common(p)
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's duration_s, else 10)",
    )
    p.add_argument(
        "--scenario", metavar="FILE", help="scenario TOML (initial state, wind, overrides)"
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="in real time: the twins in another process, reached over a pty and SLCAN",
    )
    p.add_argument(
        "--dash", action="store_true", help="real time, with the dashboard in this terminal"
    )
    p.add_argument(
        "--log", metavar="PATH", help="MCAP log path (default: log.dir/<id>-sim-<time>.mcap)"
    )
    p.add_argument("--no-log", action="store_true", help="do not record")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("run", help="operate the physical stand (devices from rig.toml)")
    _common(p)
    p.add_argument(
        "--log", metavar="PATH", help="MCAP log path (default: log.dir/<id>-run-<time>.mcap)"
    )
    p.add_argument("--no-log", action="store_true", help="do not record (not recommended)")
    p.add_argument("--dash", action="store_true", help="the dashboard in this terminal")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("calibrate", help="zero the probes or measure the gyro bias, motors off")
    _common(p)
    p.add_argument("what", choices=("probes", "imu"), help="what to calibrate")
    p.add_argument(
        "--timeout", type=float, default=30.0, metavar="S", help="give up after S seconds"
    )
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "twin", help="(for rig sim --realtime) the simulated stand behind a pty and SLCAN"
    )
    _common(p)
    p.add_argument(
        "--truth-fd",
        type=int,
        metavar="FD",
        help="send the true wind on this datagram socket (rig sim --realtime)",
    )
    p.set_defaults(func=cmd_twin)

    p = sub.add_parser("model", help="evaluate the stand's models")
    msub = p.add_subparsers(dest="model_command", metavar="MODEL", parser_class=_Parser)
    msub.required = True
    pf = msub.add_parser("flapping", help="blade flapping in an edgewise wind (Fig. 2)")
    _common(pf)
    pf.add_argument("--wind", type=float, required=True, metavar="V", help="in-plane wind, m/s")
    pf.add_argument("--rpm", type=float, default=None, help="rotor speed (default: nominal)")
    pf.add_argument("--json", action="store_true", help="print one JSON object")
    pf.set_defaults(func=cmd_model_flapping)

    p = sub.add_parser("gains", help="gains for Prop. 2 (Eq. 28) over an operating envelope")
    _common(p)
    p.add_argument(
        "--epsilon",
        type=float,
        default=None,
        metavar="N",
        help="authority kept for stabilisation (default: controller.epsilon_N)",
    )
    p.add_argument(
        "--max-rate",
        type=float,
        default=5.0,
        metavar="RAD_S",
        help="bound on |p|, |q|, |r| (default 5)",
    )
    p.add_argument(
        "--max-wind",
        type=float,
        default=20.0,
        metavar="M_S",
        help="largest in-plane wind (default 20); sets beta_max and phi_D",
    )
    p.add_argument(
        "--max-angle",
        type=float,
        default=30.0,
        metavar="DEG",
        help="largest initial attitude error (default 30)",
    )
    p.add_argument(
        "--initial-rate-error",
        type=float,
        default=None,
        metavar="RAD_S",
        help="|e_Omega(0)| (default: the corner of the rate box)",
    )
    p.add_argument(
        "--zeta", type=float, default=1.0, help="damping ratio of the design (default 1)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_gains)

    p = sub.add_parser("paper", help="reproduce the paper's Fig. 2 and Figs. 3-7 (PNG + JSON)")
    _common(p)
    p.add_argument(
        "--out", metavar="DIR", default="paper", help="output directory (default ./paper)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        metavar="N",
        help="processes for the seven scenario runs (default: one per core; 1: one by one)",
    )
    p.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("report", help="figures and a summary table from one or more logs")
    _common(p)
    p.add_argument("logs", nargs="+", metavar="LOG", help="MCAP logs (several: overlaid)")
    p.add_argument(
        "--out", metavar="DIR", default="report", help="output directory (default ./report)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("replay", help="re-run a log through the estimator and controller")
    p.add_argument("log", metavar="LOG", help="an MCAP log of flowrig")
    p.add_argument(
        "--rerun", action="store_true", help="feed the logged samples through the loop again"
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="publishing: 1 as recorded, N faster, 0 at once"
    )
    p.add_argument(
        "--start", type=float, default=0.0, metavar="S", help="publishing: seek to S s of log time"
    )
    p.add_argument(
        "--config", metavar="PATH", help="re-run with this configuration (default: the logged one)"
    )
    p.add_argument("-o", "--out", metavar="PATH", help="new log (default: LOG with .rerun.mcap)")
    p.add_argument(
        "--no-log",
        action="store_true",
        help="the comparison only, no new log (runs the compiled kernel where numba is installed)",
    )
    p.add_argument("--json", action="store_true", help="print the comparison as one JSON object")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "soak", help="long lockstep dry run with gusts and faults: gaps, memory growth, leaks"
    )
    _common(p)
    p.add_argument(
        "--duration", type=float, default=3600.0, metavar="S", help="simulated seconds (3600)"
    )
    p.add_argument("--seed", type=int, default=1, help="seed of the faults and the stand (1)")
    p.add_argument(
        "--log", metavar="PATH", help="MCAP log path (default: log.dir/<id>-soak-<time>.mcap)"
    )
    p.add_argument("--out", metavar="FILE.md", help="write the report as markdown")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser("experiment", help="run a matrix of scenario variants across the cores")
    _common(p)
    p.add_argument("file", metavar="FILE", help="experiment TOML (base scenario + [matrix])")
    p.add_argument(
        "--out", metavar="DIR", default=None, help="output directory (default ./experiments/<name>)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser(
        "campaign", help="inject every fault on purpose; measure the outcome; write the table"
    )
    _common(p)
    p.add_argument(
        "--out",
        metavar="FILE.md",
        default="docs/fault-campaign.md",
        help="the Markdown table (docs/fault-campaign.md); - for stdout only",
    )
    p.add_argument("--only", metavar="TEXT", help="only the cases whose name contains TEXT")
    p.add_argument("--keep-logs", metavar="DIR", help="keep each case's log in DIR")
    p.add_argument(
        "--no-process", action="store_true", help="in-loop cases only (no signals, disk, Zenoh)"
    )
    p.add_argument("--json", action="store_true", help="also print the results as JSON")
    p.set_defaults(func=cmd_campaign)

    p = sub.add_parser("devices", help="open every configured device: rate, health, last sample")
    _common(p)
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="wait per device (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print the reports as JSON")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--dry-run",
        dest="dry_run",
        action="store_const",
        const=True,
        default=None,
        help="open the twins of the simulated stand",
    )
    mode.add_argument(
        "--hardware",
        dest="dry_run",
        action="store_const",
        const=False,
        help="open the real devices only",
    )
    p.set_defaults(func=_cmd_devices)

    from rig.logtools import add_log_commands

    add_log_commands(sub)

    p = sub.add_parser("dash", help="the terminal dashboard, attached to a running rig over Zenoh")
    _common(p)
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="the rig's Zenoh endpoint (default: bus.listen of the configuration)",
    )
    p.set_defaults(func=cmd_dash)

    p = sub.add_parser("config", help="check or show the resolved configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", parser_class=_Parser)
    csub.required = True
    pc = csub.add_parser("check", help="validate the configuration; exit 2 with the key on error")
    _common(pc)
    pc.set_defaults(func=cmd_config_check)
    ps = csub.add_parser("show", help="print every key with its value, unit and meaning")
    _common(ps)
    ps.add_argument("--json", action="store_true", help="print the resolved configuration as JSON")
    ps.set_defaults(func=cmd_config_show)
    return parser


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (value > 0.0 and value < float("inf")):
        raise ConfigError(f"{name}: must be a positive number, got {value}")


def cmd_model_flapping(args: argparse.Namespace) -> int:
    from rig.config import load_config
    from sim.flapping import flapping_report

    cfg = load_config(args.config)
    if not (0.0 <= args.wind < 200.0):
        raise ConfigError(f"--wind: must be in [0, 200) m/s, got {args.wind}")
    _positive("--rpm", args.rpm)
    rep = flapping_report(cfg.plant, args.wind, args.rpm)
    if args.json:
        print(json.dumps(rep))
        return EXIT_OK
    units = {"deg": "deg", "Nm": "N m", "N": "N", "rpm": "rpm", "m_s": "m/s", "rad": "N m/rad"}
    for key, value in rep.items():
        unit = next((u for suffix, u in units.items() if key.endswith(suffix)), "")
        print(f"{key:<22} {value:12.6g} {unit}")
    return EXIT_OK


def cmd_gains(args: argparse.Namespace) -> int:
    import math

    from control.gains import Envelope, check_gains, design_gains
    from rig.config import load_config
    from rig.runtime import control_model
    from sim.flapping import flapping_table

    cfg = load_config(args.config)
    eps = cfg.controller.epsilon_N if args.epsilon is None else args.epsilon
    for name, v in (("--epsilon", eps), ("--max-rate", args.max_rate), ("--zeta", args.zeta)):
        _positive(name, v)
    if not (0.0 <= args.max_wind < 200.0):
        raise ConfigError(f"--max-wind: must be in [0, 200) m/s, got {args.max_wind}")
    if not (0.0 <= args.max_angle < 180.0):
        raise ConfigError(f"--max-angle: must be in [0, 180) deg, got {args.max_angle}")
    beta, phi = flapping_table(cfg.plant, [args.max_wind])
    env = Envelope(
        max_rate_rad_s=(args.max_rate,) * 3,
        max_initial_angle_deg=args.max_angle,
        beta_max_rad=float(beta[0]),
        k_beta_Nm_rad=cfg.plant.hinge_spring_Nm_rad,
        sin_phi_D=abs(math.sin(float(phi[0]))),
        initial_rate_error_rad_s=args.initial_rate_error,
        max_wind_m_s=args.max_wind,
    )
    model = control_model(cfg.plant)
    try:
        rec = design_gains(model, eps, env, zeta=args.zeta)
        cur = check_gains(model, cfg.controller.k_R, cfg.controller.k_Omega, eps, env)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    if args.json:
        print(json.dumps({"recommended": rec.as_dict(), "configured": cur.as_dict()}))
        return EXIT_OK
    print("== recommended gains")
    print(rec.format())
    c = cfg.controller
    print(f"\n== configured gains (k_R = {c.k_R:g}, k_Omega = {c.k_Omega:g})")
    print(cur.format())
    return EXIT_OK


def cmd_paper(args: argparse.Namespace) -> int:
    from rig.config import load_config
    from rig.paper import reproduce

    cfg = load_config(args.config)
    out = Path(args.out)
    quiet = args.json

    def progress(name: str) -> None:
        if not quiet:
            print(f"  ran {name}", flush=True)

    if args.workers < 0:
        raise ConfigError(f"--workers: must be >= 0, got {args.workers}")
    res = reproduce(out, cfg, progress=progress, workers=args.workers or None)
    if args.json:
        print(json.dumps({k: res[k] for k in ("fig2", "gust", "rates", "figures")}))
        return EXIT_OK
    f2, g, r = res["fig2"], res["gust"], res["rates"]
    print(
        f"Fig. 2   beta_max reaches {f2['beta_max_bound_deg']:.3f} deg"
        f" at {f2['wind_at_bound_m_s']:.1f} m/s"
        f" (paper: about {f2['paper_wind_at_bound_m_s']:.0f} m/s)"
    )
    print(
        f"Fig. 4   gust peak error {g['peak_error_deg_flow']:.3f} deg with flow sensing,"
        f" {g['peak_error_deg_inertial']:.3f} deg without (paper: ~0.3 vs ~2);"
        f" saturated == unsaturated: {g['saturated_equals_unsaturated']}"
    )
    print(f"         wind estimate RMS error {g['rms_wind_error_m_s']:.3f} m/s")
    print(
        f"Fig. 7   unsaturated peak demand {r['unsaturated_peak_demand_over_T_max']:.1f}"
        " x T_max (paper: >5)"
    )
    print(
        f"Fig. 6   peak error: clip {r['peak_error_deg_clip']:.1f} deg, prioritized"
        f" {r['peak_error_deg_prioritized']:.1f} deg,"
        f" unsaturated {r['peak_error_deg_unsaturated']:.1f} deg"
    )
    print(f"wrote {len(res['figures'])} figures and paper.json to {out}")
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from rig.report import format_table, report

    res = report(args.logs, Path(args.out))
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res["runs"]))
        print(f"wrote {len(res['figures'])} figures and summary.json to {args.out}")
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    from rig.replay import run_rerun

    if not args.rerun:
        from rig.playback import replay_on_bus

        if not (args.speed >= 0.0 and args.start >= 0.0):
            raise ConfigError(f"--speed and --start: must be >= 0, got {args.speed}, {args.start}")
        print("replay: p pause, r resume, s step, seek T, speed N, q quit", file=sys.stderr)
        n = replay_on_bus(args.log, args.config, args.speed, args.start)
        print(f"replay: published {n} messages", file=sys.stderr)
        return EXIT_OK
    if args.no_log and args.out:
        raise ConfigError(
            "replay: --no-log and --out: choose one",
            hint="--no-log writes no file; drop it to write the new log to --out",
        )
    res = run_rerun(args.log, args.out, args.config, log_out=not args.no_log).as_dict()
    if args.json:
        print(json.dumps(res))
    else:
        print(f"ticks re-run          {res['ticks']}")
        print(f"max |thrust diff|     {res['max_abs_thrust_diff_N']:.6g} N")
        print(f"rms thrust diff       {res['rms_thrust_diff_N']:.6g} N")
        print(f"identical commands    {res['identical']}")
        print(f"configuration         {res['config']}")
        print(f"new log               {res['log'] or 'none (--no-log)'}")
        print(f"computed by           {res['engine']}")
        print(
            f"wall time             {res['wall_s']:.2f} s ({res['realtime_factor']:.1f}x real time)"
        )
    return EXIT_OK


def cmd_campaign(args: argparse.Namespace) -> int:
    from rig.campaign import cmd_campaign as campaign

    return campaign(args)


def cmd_soak(args: argparse.Namespace) -> int:
    from rig.soak import cmd_soak as soak

    return soak(args)


def cmd_experiment(args: argparse.Namespace) -> int:
    from rig.experiment import load_experiment, run_experiment
    from rig.report import format_table

    exp = load_experiment(args.file)
    out = Path(args.out) if args.out else Path("experiments") / exp.name
    res = run_experiment(exp, out, args.config, progress=not args.json and sys.stderr.isatty())
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res["runs"]))
        n, w, t = res["variants"], res["workers"], res["wall_s"]
        print(f"{n} runs on {w} workers in {t:.1f} s; report in {out}")
    return EXIT_OK


def _cmd_devices(args: argparse.Namespace) -> int:
    from rig.devices import cmd_devices

    return cmd_devices(args)


def cmd_config_check(args: argparse.Namespace) -> int:
    from rig.config import config_hash, load_config

    cfg = load_config(args.config)
    print(f"{cfg.source}: ok (config hash {config_hash(cfg)})")
    return EXIT_OK


def cmd_config_show(args: argparse.Namespace) -> int:
    from rig import schema
    from rig.config import load_config, to_dict

    cfg = load_config(args.config)
    if args.json:
        print(json.dumps(to_dict(cfg), indent=2))
        return EXIT_OK
    rows = schema.describe(cfg)
    width = max(len(r[0]) for r in rows)
    print(f"# resolved from {cfg.source}")
    for key, value, unit, doc in rows:
        if key == "source":
            continue
        shown = json.dumps(value) if not isinstance(value, str) else value
        line = f"{key:<{width}}  {shown}"
        extra = " ".join(x for x in (f"[{unit}]" if unit else "", doc) if x)
        print(f"{line:<{width + 26}}  {extra}" if extra else line)
    return EXIT_OK


def _format_summary(s: dict[str, Any]) -> str:
    thr = ", ".join(f"{t:.3f}" for t in s["peak_thrust_N"])
    lines = [
        f"ticks            {s['ticks']}  ({s['sim_s']:.3f} s simulated)",
        f"peak error       {s['peak_error_deg']:.3f} deg",
        f"final error      {s['final_error_deg']:.4f} deg",
        f"peak thrust      [{thr}] N",
        f"steady error     {s['steady_error_deg']:.4f} deg (mean of the last 10 %)",
        "settle time      "
        + (f"{s['settle_time_s']:.3f} s" if s["settle_time_s"] is not None else "not settled")
        + " (0.1 deg band)",
        f"final mode       {s['final_mode']} ({s['events']} supervisor events)",
        f"wall time        {s['wall_s']:.3f} s  (real-time factor {s['realtime_factor']:.1f}x)",
        f"log              {s['log'] or '(not recorded)'}",
    ]
    return "\n".join(lines)


def _with_dash(args: argparse.Namespace, child_args: list[str], dry_run: bool) -> int:
    """Run the rig in a child process (its output to a file) and the dashboard here."""
    import signal
    import subprocess
    import time

    from rig.bus import RigClient
    from rig.config import load_config
    from rig.dash import ZenohLink, run_dash

    cfg = load_config(args.config)
    if not cfg.bus.enabled:
        raise ConfigError("--dash: needs the bus (bus.enabled = true)")
    Path(cfg.log.dir).mkdir(parents=True, exist_ok=True)
    out_path = Path(cfg.log.dir) / f"{cfg.rig.id}-console-{time.strftime('%Y%m%d-%H%M%S')}.txt"
    cmd = [sys.executable, "-m", "rig", *child_args]
    if args.config:
        cmd += ["--config", args.config]
    with out_path.open("w") as out:
        child = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT
        )
    try:
        deadline = time.monotonic() + 30.0

        def gone() -> None:
            if child.poll() is not None or time.monotonic() > deadline:
                lines = out_path.read_text().strip().splitlines()
                raise RigError(
                    f"the rig did not come up on the bus; its output is in {out_path}",
                    hint=lines[-1] if lines else "",
                )

        client = None
        while client is None:  # the child needs a moment before it listens
            try:
                client = RigClient(cfg.bus, cfg.rig.id)
            except RigError:
                gone()
                time.sleep(0.3)
        with client:
            while client.status(timeout_s=0.5) is None:
                gone()
                time.sleep(0.2)
            limits = {
                "nominal_thrust_N": cfg.plant.nominal_thrust_N,
                "max_thrust_N": cfg.plant.max_thrust_N,
            }
            code = run_dash(ZenohLink(client), cfg.rig.id, dry_run, config=limits)
    finally:
        if child.poll() is None:
            child.send_signal(signal.SIGINT)  # the rig e-stops, stops and closes its log
            try:
                child.wait(15.0)
            except subprocess.TimeoutExpired:
                child.kill()
    print(f"rig output: {out_path}", file=sys.stderr)
    return code


def cmd_dash(args: argparse.Namespace) -> int:
    from rig.bus import RigClient
    from rig.config import load_config
    from rig.dash import ZenohLink, run_dash

    cfg = load_config(args.config)
    with RigClient(
        cfg.bus, cfg.rig.id, connect=tuple(args.connect) if args.connect else None
    ) as client:
        status = client.status(timeout_s=1.0)
        dry = bool(status.get("dry_run")) if status else False
        return run_dash(
            ZenohLink(client),
            cfg.rig.id,
            dry,
            config={
                "nominal_thrust_N": cfg.plant.nominal_thrust_N,
                "max_thrust_N": cfg.plant.max_thrust_N,
            },
        )


def cmd_sim(args: argparse.Namespace) -> int:
    if getattr(args, "dash", False):
        child = ["sim", "--realtime", "--duration", str(args.duration or 600.0)]
        if args.scenario:
            child += ["--scenario", args.scenario]
        if args.no_log:
            child += ["--no-log"]
        elif args.log:
            child += ["--log", args.log]
        return _with_dash(args, child, dry_run=True)
    from rig.config import load_config
    from rig.dryrun import default_log_path, run_lockstep
    from rig.scenario import load_scenario

    cfg = load_config(args.config)
    scenario = load_scenario(args.scenario, cfg) if args.scenario else None
    if scenario is not None:
        cfg = scenario.config
    duration = (
        args.duration
        if args.duration is not None
        else (scenario.duration_s if scenario is not None else 10.0)
    )
    if not (duration > 0):
        raise ConfigError(f"--duration: must be > 0, got {duration}")
    log_path: Path | None = None
    if not args.no_log and cfg.log.enabled:
        log_path = Path(args.log) if args.log else default_log_path(cfg, "sim")
    if args.realtime:
        if scenario is not None and (scenario.setpoints or scenario.faults):
            raise ConfigError("--realtime: scenario setpoint and fault schedules need lockstep")
        return _realtime_sim(args, cfg, duration, log_path)
    summary = asyncio.run(run_lockstep(cfg, duration, log_path, scenario=scenario))
    d = summary.as_dict()
    if args.json:
        print(json.dumps(d))
    else:
        print(_format_summary(d))
    return EXIT_OK


def _realtime_sim(
    args: argparse.Namespace, cfg: Any, duration: float, log_path: Path | None
) -> int:
    from rig.session import realtime_dry_run

    if args.config is None and Path("rig.toml").is_file():
        args.config = "rig.toml"
    res, loop = asyncio.run(realtime_dry_run(cfg, args.config, duration, log_path))
    s = loop.summary
    st = loop.stats.message(0.0, loop.sink.dropped if loop.sink is not None else 0)
    d = {
        "ticks": s.ticks,
        "sim_s": s.ticks * loop.dt,
        "wall_s": res.wall_s,
        "realtime_factor": 1.0,
        "peak_error_deg": s.peak_error_deg,
        "final_error_deg": s.final_error_deg,
        "peak_thrust_N": list(s.peak_thrust_N),
        "steady_error_deg": s.steady_error_deg(),
        "settle_time_s": s.settle_time_s() if s.settle_time_s() != float("inf") else None,
        "log": str(log_path) if log_path else None,
        "final_mode": res.final_mode,
        "events": len(loop.supervisor.events),
        "end": res.reason,
        # The loop statistics cover its last `window` ticks, not the run (the log has each).
        "latency_window_ticks": st.window,
        "latency_p50_us": st.latency_p50_us,
        "latency_max_us": st.latency_max_us,
        "period_jitter_ms": st.period_jitter_ms,
        "missed_imu": st.missed_imu,
        "overruns": st.overruns,
        # How often the CAN readers read an IMU frame that had come in before decoding
        # (rig.live._Receivers): of the run, not the window.
        "imu_reads_before_can": res.imu_reads_before_can,
    }
    s.close()
    if args.json:
        print(json.dumps(d))
    else:
        print(_format_summary(d))
        print(
            f"latency (last {st.window} ticks) p50 {st.latency_p50_us:.0f} us,"
            f" max {st.latency_max_us:.0f} us; jitter {st.period_jitter_ms:.3f} ms;"
            f" missed IMU samples {st.missed_imu}; ended: {res.reason}"
        )
    if res.reason != "duration reached":
        print(f"rig: error: the real-time dry run ended early: {res.reason}", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    if args.dash:
        child = (
            ["run"]
            + (["--no-log"] if args.no_log else [])
            + (["--log", args.log] if args.log else [])
        )
        return _with_dash(args, child, dry_run=False)
    from rig.config import load_config
    from rig.dryrun import default_log_path
    from rig.session import run_hardware

    cfg = load_config(args.config)
    log_path = (
        None
        if args.no_log or not cfg.log.enabled
        else (Path(args.log) if args.log else default_log_path(cfg, "run"))
    )
    print(
        f"rig run: logging to {log_path}" if log_path else "rig run: NOT logging", file=sys.stderr
    )
    res = run_hardware(cfg, log_path)
    print(
        f"rig run: ended ({res.reason}) in {res.final_mode} after {res.ticks} ticks",
        file=sys.stderr,
    )
    if res.gos:
        print(format_gos(res.gos, 1.0 / cfg.loop.rate_hz))
    for go in res.gos:
        go.close()
    if log_path is not None:
        print(f"log: {log_path}  (figures: rig report {log_path})")
    return EXIT_OK


def format_gos(gos: Sequence[SummaryTracker], dt_s: float) -> str:
    """A table of a session's gos (:attr:`rig.runtime.Loop.gos`): each counted from its own
    first controlled tick, as `rig report` counts the runs of the log."""
    head = (
        f"{'go':>3}  {'start [s]':>10}  {'length [s]':>10}  {'peak [deg]':>10}"
        f"  {'steady [deg]':>12}  {'settle [s]':>11}  peak thrust [N]"
    )
    lines = [head]
    for k, g in enumerate(gos, 1):
        settle = g.settle_time_s()
        shown = "not settled" if settle == float("inf") else f"{settle:.3f}"
        thrust = ", ".join(f"{t:.3f}" for t in g.peak_thrust_N)
        lines.append(
            f"{k:>3}  {g.t_first_s:>10.3f}  {g.ticks * dt_s:>10.3f}  {g.peak_error_deg:>10.3f}"
            f"  {g.steady_error_deg():>12.4f}  {shown:>11}  [{thrust}]"
        )
    return "\n".join(lines)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from rig.calibrate_cmd import calibrate

    return calibrate(args)


def cmd_twin(args: argparse.Namespace) -> int:
    from rig.session import twin_main

    return twin_main(args.config, args.truth_fd)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    try:
        code: int = args.func(args)
        return code
    except ConfigError as err:
        _report(err, debug)
        return EXIT_USAGE
    except RigError as err:
        _report(err, debug)
        return EXIT_FAIL
    except KeyboardInterrupt:
        print("rig: interrupted", file=sys.stderr)
        return EXIT_FAIL
    except BrokenPipeError:
        # Output piped into `head` and friends: not an error of ours.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


def _report(err: RigError, debug: bool) -> None:
    if debug:
        traceback.print_exception(err)
    print(f"rig: error: {err}", file=sys.stderr)
    if err.hint:
        print(f"rig: hint: {err.hint}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
