"""Arguments and formatting shared by the ``acldt`` subcommands."""

from __future__ import annotations

import argparse
from pathlib import Path

from flight_sw.backends import DEFAULT_BACKEND, backend_names
from flight_sw.upload import default_key_path
from plant_sim.vehicle import Vehicle, load_vehicle

from ..analysis.cases import CASE_NUMBERS, MARGIN_UNITS, Case, get_case, load_params_file
from ..analysis.transient import TransientConfig
from ..errors import UsageError

DEFAULT_POINT = "initial"  # every case publishes an initial point; cases 5-6 publish no final one


def case_number(text: str) -> int:
    """``text`` as a published case number (argparse type; anything else is a usage error, exit 2)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a case number {CASE_NUMBERS[0]}-{CASE_NUMBERS[-1]}, "
                                         f"got {text!r}") from None
    if v not in CASE_NUMBERS:
        raise argparse.ArgumentTypeError(f"the study has cases {CASE_NUMBERS[0]}-{CASE_NUMBERS[-1]}, got {v}")
    return v


def positive_int(text: str, least: int = 1) -> int:
    """``text`` as a whole number >= ``least`` (argparse type; anything else is a usage error, exit 2)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < least:
        raise argparse.ArgumentTypeError(f"must be at least {least}, got {v}")
    return v


def non_negative_int(text: str) -> int:
    """``text`` as a whole number >= 0 (argparse type; anything else is a usage error, exit 2)."""
    return positive_int(text, least=0)


def add_case(p: argparse.ArgumentParser) -> None:
    """``--case N``: the published case (required)."""
    p.add_argument("--case", type=case_number, required=True, metavar="N",
                   help=f"published case {CASE_NUMBERS[0]}-{CASE_NUMBERS[-1]}")


def add_design(p: argparse.ArgumentParser, what: str = "design") -> None:
    """``--point`` | ``--params``: the design to use."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--point", choices=("initial", "final"), default=DEFAULT_POINT,
                   help=f"published {what} point (default {DEFAULT_POINT}: every case has one; "
                   "cases 5-6 publish no final)")
    g.add_argument("--params", metavar="FILE.toml", help="design parameters: k_f, zero, pole1, "
                   "pole2 (fourth order only), tau_est, kfb, kv_lr, kd_lr (0 for conventional load "
                   "relief), tau_lr")


def add_vehicle(p: argparse.ArgumentParser) -> None:
    """``--vehicle FILE.toml``: the vehicle file (default: the package's)."""
    p.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")


def add_backend(p: argparse.ArgumentParser, default: str = DEFAULT_BACKEND) -> None:
    """``--backend``: the float64 reference by default in process (evaluate, optimize, bode); ``acldt sil``
    passes the flight-software process's default (``fixed``)."""
    why = "the flight-software process's law" if default != DEFAULT_BACKEND else "the reference law"
    p.add_argument("--backend", choices=backend_names(), default=default,
                   help=f"numeric backend of the control law (default {default}, {why}); "
                        f"every --json output names it")


def add_noise(p: argparse.ArgumentParser) -> None:
    """``--no-noise``, ``--seed S``: the IMU noise and its seed."""
    p.add_argument("--no-noise", action="store_true", help="turn IMU noise off (quantisation stays)")
    p.add_argument("--seed", type=int, default=1, help="IMU noise seed (default 1)")


def add_condition(p: argparse.ArgumentParser) -> None:
    """``--condition NAME``: fly the loop under an off-nominal condition (spec §7, docs/robustness.md)."""
    from ..analysis.conditions import condition_names

    p.add_argument("--condition", choices=condition_names(), default="nominal",
                   help="off-nominal condition the loop flies (default nominal); the flight software's "
                   "estimator is told the condition's thrust, mass and inertia (docs/robustness.md)")


def add_json(p: argparse.ArgumentParser) -> None:
    """``--json``: print one JSON object instead of text."""
    p.add_argument("--json", action="store_true", help="print one JSON object")


def vehicle_of(args: argparse.Namespace) -> Vehicle:
    """The vehicle of ``--vehicle`` (the package's without it); an invalid file raises DataError (exit 2)."""
    path = getattr(args, "vehicle", None)
    return load_vehicle(path) if path else load_vehicle()


def config_of(args: argparse.Namespace) -> TransientConfig:
    """The transient configuration of ``--no-noise``, ``--seed`` and ``--backend`` (float64 without it)."""
    return TransientConfig(noise=not args.no_noise, seed=args.seed, backend=getattr(args, "backend", "float64"))


def design_of(args: argparse.Namespace, case: Case | None = None) -> tuple[dict[str, float], str]:
    """(design parameters, point name) of ``--params`` or ``--point``."""
    case = case or get_case(args.case)
    if args.params:
        return load_params_file(args.params, case), "custom"
    return dict(case.point(args.point).params), args.point


def output_file(path: str, what: str) -> Path:
    """``path`` as an output file whose folder exists (no folder is created silently)."""
    p = Path(path)
    if not p.parent.is_dir():
        raise UsageError(f"{what} {p}: the folder {p.parent} does not exist")
    if p.is_dir():
        raise UsageError(f"{what} {p} is a folder; give a file name")
    return p


def output_folder(path: str, what: str) -> Path:
    """``path`` as an output folder: created if missing, but only inside an existing parent."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{what} {p} exists and is not a folder")
    if not p.parent.is_dir():
        raise UsageError(f"{what} {p}: the folder {p.parent} does not exist")
    try:
        p.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create {what} {p}: {exc.strerror}") from exc
    return p


def report_folder(out: str | None, name: str) -> Path:
    """``--out`` as a checked output folder, or ``out/NAME`` by default (``out/``, git-ignored, made if
    missing): a report never lands in a folder git would offer to commit."""
    if out is not None:
        return output_folder(out, "the output folder")
    Path("out").mkdir(exist_ok=True)
    return output_folder(str(Path("out") / name), "the output folder")


def unit_of(margin: str) -> str:
    """The unit of ``margin`` (``dB`` or ``deg``)."""
    return MARGIN_UNITS[margin]


def fmt_margin(margin: str, value: float | None, width: int = 9, digits: int = 3) -> str:
    """A margin value with its unit, ``none`` where the band has no crossing."""
    return f"{'none':>{width}}" if value is None else f"{value:{width}.{digits}f} {unit_of(margin)}"


def _within(convert, lo: float, hi: float, what: str):
    """An argparse type: ``text`` converted and within [lo, hi] (anything else a usage error, exit 2)."""
    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not lo <= v <= hi:
            bounds = f"within {lo:g}..{hi:g}" if hi < float("inf") else f"at least {lo:g}"
            raise argparse.ArgumentTypeError(f"{what} must be {bounds}, got {text}")
        return v
    return parse


_port = _within(int, 0, 65535, "a port number")
_seconds = _within(float, 0.0, float("inf"), "seconds")


def add_recording(p: argparse.ArgumentParser, what: str, *, bus: bool = False) -> None:
    """``--rrd FILE`` and one live viewer (``--spawn``, ``--connect URL`` or ``--serve`` with its ports):
    a Rerun recording of ``what`` (docs/rerun.md); ``bus``: also the hidden option by which a bench
    command re-executed on the bus forwards its frames to the recorder on the host."""
    p.add_argument("--rrd", metavar="FILE.rrd", help=f"write a Rerun recording of {what} (open it with "
                   "`rerun FILE.rrd`); its folder must exist")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="stream the recording live to a Rerun viewer started "
                      "here (needs a display)")
    live.add_argument("--connect", metavar="URL", help="stream the recording live to a running Rerun viewer "
                      "(e.g. rerun+http://127.0.0.1:9876/proxy)")
    live.add_argument("--serve", action="store_true", help="serve the recording live from here: Rerun's web viewer "
                      "and gRPC server; open the printed URL in a browser (over SSH: forward both ports, "
                      "docs/rerun.md)")
    p.add_argument("--web-port", type=_port, default=9090, metavar="PORT",
                   help="--serve: the web viewer's HTTP port (default 9090; 0: a free one)")
    p.add_argument("--grpc-port", type=_port, default=9876, metavar="PORT",
                   help="--serve: the gRPC port the recording is served on (default 9876; 0: a free one)")
    p.add_argument("--serve-bind", default="127.0.0.1", metavar="ADDR",
                   help="--serve: the address the recording is served on (default 127.0.0.1: this machine and "
                   "SSH forwards only; 0.0.0.0 for every interface)")
    p.add_argument("--keep-serving", type=_seconds, default=None, metavar="S",
                   help="--serve: once done, keep serving S seconds for a browser opened late (default: until "
                   "Ctrl-C)")
    if bus:
        p.add_argument("--forward-frames", metavar="FILE", help=argparse.SUPPRESS)


def recording_target(args: argparse.Namespace) -> Path | None:
    """The checked ``--rrd`` output file, or ``None``."""
    rrd = getattr(args, "rrd", None)
    return output_file(rrd, "--rrd") if rrd else None


def serve_of(args: argparse.Namespace):
    """The ``--serve`` server with its ports checked free (0 resolved), or ``None``; a port taken is a
    usage error (exit 2)."""
    from bus_defs.rerun_stream import Serve, ViewerError

    if not getattr(args, "serve", False):
        return None
    try:
        return Serve(grpc_port=args.grpc_port, web_port=args.web_port, bind=args.serve_bind).resolved()
    except ViewerError as exc:
        raise UsageError(str(exc)) from None


def records(args: argparse.Namespace) -> bool:
    """Whether the command is asked for a recording (a file or a live viewer)."""
    return bool(getattr(args, "rrd", None) or getattr(args, "spawn", False) or getattr(args, "connect", None)
                or getattr(args, "serve", False))


def recording_argv(args: argparse.Namespace, host=None) -> list[str]:
    """What a bench command re-executed on the bus is told to record: the frames forwarded to ``host``
    (the recording made here), else the recording options again (``--rrd`` made absolute: the guest's
    root is the host's)."""
    if host is not None:
        return host.argv()
    out = ["--rrd", str(Path(args.rrd).resolve())] if getattr(args, "rrd", None) else []
    out += ["--spawn"] if getattr(args, "spawn", False) else []
    out += ["--connect", args.connect] if getattr(args, "connect", None) else []
    if getattr(args, "serve", False):
        out += ["--serve", "--web-port", str(args.web_port), "--grpc-port", str(args.grpc_port),
                "--serve-bind", args.serve_bind]
    return out


def say_to_stderr(prog: str):
    """A progress printer: ``prog: line`` on stderr."""
    import sys

    def say(line: str) -> None:
        print(f"{prog}: {line}", file=sys.stderr, flush=True)
    return say


def recording_of(args: argparse.Namespace, name: str, blueprint=None):
    """The recording context of ``--rrd`` and the live viewer options (yields ``None`` without them); a
    served recording stays up until the command has printed its report (``main`` calls
    :func:`acldt_opt.record.session.finish_serving`)."""
    from ..record import recording

    return recording(name, rrd=recording_target(args), spawn=getattr(args, "spawn", False),
                     connect=getattr(args, "connect", None), serve=serve_of(args),
                     keep_serving_s=getattr(args, "keep_serving", None), blueprint=blueprint,
                     say=say_to_stderr(f"acldt {getattr(args, 'command', '')}".strip()), defer=True)


def host_recording(args: argparse.Namespace, name: str, *, wall_time: bool | None = None, model=None):
    """The recording a bench command makes here while it re-executes itself on the bus (the frames
    forwarded: :class:`acldt_opt.record.live.HostRecording`), or ``None`` when it records nothing here:
    nothing asked, or this is itself the one-CPU guest (a command started inside it records on the
    bus, after the run in real time: REC-12)."""
    from bus_defs.config import BusConfig

    from ..bus_host.vcan import in_guest

    if not records(args) or in_guest(BusConfig.from_args(args).channel):
        return None
    from ..record.live import HostRecording

    rrd = recording_target(args)
    return HostRecording(name, rrd=rrd.resolve() if rrd else None, spawn=args.spawn, connect=args.connect,
                         serve=serve_of(args), keep_serving_s=args.keep_serving, wall_time=wall_time, model=model,
                         say=say_to_stderr(f"acldt {getattr(args, 'command', '')}".strip()))


def bench_argv(args: argparse.Namespace, channel: str) -> list[str]:
    """What a bench command (``acldt sil``, ``acldt measure``) passes again when it re-executes itself on
    the bus (paths made absolute): the case and design, mode, seed, law, progress timeout, channel,
    the bench key and counter file, the vehicle and the flight software's debug delay."""
    out = ["--case", str(args.case)]
    out += ["--params", str(Path(args.params).resolve())] if args.params else ["--point", args.point]
    out += ["--mode", args.mode, "--seed", str(args.seed), "--backend", args.backend,
            "--progress-timeout", repr(args.progress_timeout), "--can-channel", channel,
            "--key-file", str(Path(args.key_file or default_key_path()).resolve())]
    if args.state_file:
        out += ["--state-file", str(Path(args.state_file).resolve())]
    if args.vehicle:
        out += ["--vehicle", str(Path(args.vehicle).resolve())]
    if args.debug_delay_cycle is not None:
        out += ["--debug-delay-cycle", str(args.debug_delay_cycle), "--debug-delay-ms", repr(args.debug_delay_ms)]
        out += ["--debug-delay-every"] if getattr(args, "debug_delay_every", False) else []
    return out
