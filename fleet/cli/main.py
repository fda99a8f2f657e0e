"""`agrifleet` command line: one sub-command per verb, and the one error path for them all.

Handlers are imported only when their verb runs, so `agrifleet scenario check` does not pay
for torch start-up of verbs it does not use. `fly`, `replay` and `calibrate` live in `fleet.cli`; the
handlers of `mock`, `plan`, `train` and `eval` live with the code they drive, outside
`fleet`, and are found through entry points (`fleet.cli.entry_points`).

Verbs raise the typed errors of the components they use; `main` turns bad input into one
line, `error: …`, naming the file, key or option and what is wrong, and exit status 2.
`scenario check` judges files, so a file it rejects is its result (status 1), not bad input.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from fleet.cli import args as cli_args
from fleet.cli import calibrate, entry_points, fly
from fleet.cli.args import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from policies.config import PRESETS  # plain data, no torch

Handler = Callable[[argparse.Namespace], int]

BAD_INPUT_ERRORS = {
    "sim.scenario": "ScenarioError",           # a scenario file
    "policies.checkpoint": "CheckpointError",  # --policy, --resume
    "fleet.replay.read": "LogReadError",       # a flight log
    "fleet.mavlink.link": "LinkUrlError",      # --connect
    "fleet.mqtt.protocol": "MqttUrlError",     # --mqtt
}
"""Bad input, by the module that defines its type; with `argparse.ArgumentTypeError` (an
option value: `fleet.cli.args.UsageError`, the mock's `OptionError`)."""


def is_bad_input(exc: BaseException) -> bool:
    """Whether `exc` is one of the bad-input errors (a scenario, checkpoint, log file or option)."""
    if isinstance(exc, argparse.ArgumentTypeError):
        return True
    # A type whose module this run never imported cannot have been raised, and importing it
    # to find out would cost the start-up (torch, pymavlink, mcap) the lazy handlers avoid.
    return any(isinstance(exc, getattr(sys.modules[module], name))
               for module, name in BAD_INPUT_ERRORS.items() if module in sys.modules)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # One line, like every other bad input; the usage is one --help away.
        self.exit(EXIT_BAD_INPUT, f"error: {message} (see `{self.prog} --help`)\n")


def _in_fleet(module: str) -> Handler:
    """The `cli_main` of a `fleet.cli` module, imported when its verb runs."""
    def run(args: argparse.Namespace) -> int:
        return int(importlib.import_module(module).cli_main(args))

    return run


def _outside_fleet(verb: str) -> Handler:
    """The handler of a verb that lives outside `fleet`, loaded from its entry point when it runs."""
    def run(args: argparse.Namespace) -> int:
        return int(entry_points.load(entry_points.VERBS, verb)(args))

    return run


def _scenario_check(args: argparse.Namespace) -> int:
    from sim.report import scenario_report
    from sim.scenario import ScenarioError, load_scenario

    status = EXIT_OK
    for path in args.paths:
        try:
            scenario = load_scenario(path)
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = EXIT_FAILED
            continue
        print(scenario_report(scenario))
    return status


def _add_dynamics_option(verb: argparse.ArgumentParser) -> None:
    """`--dynamics`, the same on every verb that flies the world model (`sim.scenario.with_dynamics`)."""
    verb.add_argument("--dynamics", default=None, metavar="px4|ardupilot|ideal|FILE",
                      help="fly this vehicle response instead of the scenario's [dynamics]: a preset, or a TOML "
                           "file with a [dynamics] table (what `agrifleet calibrate -o` writes)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="agrifleet",
        description="Fly, replay, train and evaluate multi-UAV data-collection missions.",
    )
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    scenario = verbs.add_parser("scenario", help="inspect scenario files")
    scenario_verbs = scenario.add_subparsers(dest="scenario_verb", required=True, metavar="ACTION")
    check = scenario_verbs.add_parser("check", help="validate scenario files and print their derived figures")
    check.add_argument("paths", nargs="+", metavar="PATH", help="scenario TOML file(s)")
    check.set_defaults(handler=_scenario_check)

    fly_verb = verbs.add_parser("fly", help="fly a mission over MAVLink: in-process mocks (default) or real vehicles")
    fly.add_fly_arguments(fly_verb)
    _add_dynamics_option(fly_verb)
    fly_verb.set_defaults(handler=_in_fleet("fleet.cli.fly"))

    mock = verbs.add_parser("mock", help="run K mock MAVLink autopilots (PX4 or ArduPilot) until Ctrl-C")
    mock.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file (start points, origin, energy)")
    mock.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                      help="which autopilot the mocks behave like (default px4)")
    mock.add_argument("--vehicles", type=int, default=None, metavar="K", help="how many (default: the scenario's K)")
    mock.add_argument("--first-vehicle", type=int, default=0, metavar="I",
                      help="be the scenario's vehicles I..I+K-1 (their start points), system ids 1..K: one shard of a larger fleet")
    mock.add_argument("--base-port", type=cli_args.udp_port, default=None,
                      help="vehicle i sends to 127.0.0.1:BASE+i (default 14540); with --tcp listens on BASE+10*i (default 5760)")
    mock.add_argument("--tcp", action="store_true", help="serve TCP as ArduPilot SITL does (5760, 5770, ...) instead of UDP")
    mock.add_argument("--open-after", type=float, default=0.0, metavar="S",
                      help="with --tcp: open the ports S simulated seconds after start, as a booting SITL")
    mock.add_argument("--ekf-startup-s", type=float, default=None, metavar="S",
                      help="seconds from boot until the estimator is ready (default: px4 0, ardupilot 5; SITL ~42)")
    mock.add_argument("--streams", choices=["default", "sitl"], default="default",
                      help="px4: stream from boot the mock's modest set (default) or all that PX4 SITL sends on its API port (~220 frames/s)")
    mock.add_argument("--gcs", default=None, metavar="HOST:PORT", help="second link per vehicle, e.g. 127.0.0.1:14550")
    mock.add_argument("--speedup", type=cli_args.speedup, default=1.0, metavar="X", help="simulated seconds per real second")
    mock.add_argument("--loss", type=float, default=0.0, metavar="PCT", help="packet loss, percent, each direction")
    mock.add_argument("--latency-ms", type=float, default=0.0, metavar="MS", help="added one-way latency")
    mock.add_argument("--cut-at", type=float, default=None, metavar="T", help="cut every link at T s")
    mock.add_argument("--restore-at", type=float, default=None, metavar="T2", help="restore the links at T2 s")
    mock.add_argument("--gps-loss-at", type=float, default=None, metavar="T", help="GPS fix lost at T s")
    mock.add_argument("--wind", default=None, metavar="N,E", help="constant drift north,east in m/s")
    mock.add_argument("--drain", type=float, default=1.0, metavar="F", help="battery drain factor")
    mock.add_argument("--vehicle-fault", action="append", metavar="I:KEY=VAL[:KEY=VAL]",
                      help="faults for vehicle I only (keys: loss, latency-ms, cut-at, restore-at, gps-loss-at, wind, drain)")
    _add_dynamics_option(mock)
    mock.set_defaults(handler=_outside_fleet("mock"))

    sitl = verbs.add_parser("sitl", help="run K instances of your own PX4 or ArduCopter SITL build, homed at the start points, until Ctrl-C")
    sitl.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file (start points, origin)")
    sitl.add_argument("--autopilot", choices=["px4", "ardupilot"], required=True, help="which firmware --firmware is")
    sitl.add_argument("--firmware", default=None, metavar="PATH",  # checked by the verb, which says how to build one
                      help="your build (required): PX4's build/px4_sitl_default, run with SIH; ArduPilot's arducopter binary")
    sitl.add_argument("--speedup", type=cli_args.speedup, default=1.0, metavar="X", help="firmware simulation speed factor")
    sitl.set_defaults(handler=_in_fleet("fleet.cli.sitl"))

    plan = verbs.add_parser("plan", help="classical planner: tours per UAV, measured completion steps and the lower bound")
    plan.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    plan.add_argument("--json", action="store_true", help="print the result as one JSON object")
    plan.add_argument("--plot", type=cli_args.output_file, default=None, metavar="FILE", help="draw the planner's trajectories (PNG)")
    plan.add_argument("--seed", type=int, default=0, help="env seed of the measured episode")
    plan.add_argument("--tune", action="store_true",
                      help="refine the plan's hold points, leave shares and helper offsets in the world model first "
                           "(cross-entropy search, about a minute; policies/planner/tune.py)")
    _add_dynamics_option(plan)
    plan.set_defaults(handler=_outside_fleet("plan"))

    replay = verbs.add_parser("replay", help="inspect, plot, re-score, re-publish or export an MCAP flight log")
    replay.add_argument("log", metavar="LOG", help="MCAP flight log written by `agrifleet fly`, or a .tlog, .ulg or DataFlash .BIN")
    replay.add_argument("--json", action="store_true", help="print the summary as one JSON object (the keys of fly --json)")
    replay.add_argument("--plot", type=cli_args.output_file, metavar="FILE.png", help="write the trajectory map, collection, energy/battery and speed")
    replay.add_argument("--rescore", metavar="SCENARIO.toml",
                        help="re-score the logged trajectories with this scenario's radio, energy and sensor parameters")
    replay.add_argument("--mqtt", metavar="URL", help="re-publish the telemetry on the live MQTT topic tree")
    replay.add_argument("--mqtt-prefix", type=cli_args.mqtt_prefix, default="fleet", metavar="PREFIX",
                        help="MQTT topic prefix (default fleet)")
    replay.add_argument("--foxglove", nargs="?", const=cli_args.FOXGLOVE_DEFAULT, type=cli_args.foxglove_address,
                        metavar="[HOST:]PORT", default=None,
                        help="serve the log to the Foxglove app at --speed (default 127.0.0.1:8765; binds to loopback "
                             "unless HOST names another interface, which opens it to the network: your explicit choice)")
    replay.add_argument("--speed", type=cli_args.speedup, default=1.0, metavar="X",
                        help="--mqtt and --foxglove: X times real time")
    replay.add_argument("--export-csv", type=cli_args.output_dir, metavar="DIR", help="write one CSV per channel into DIR")
    replay.add_argument("--export-tlog", type=cli_args.output_file, metavar="FILE", help="write the raw MAVLink as a .tlog")
    replay.add_argument("--salvage", action="store_true", help="write a well-formed copy of a torn log (with -o)")
    replay.add_argument("-o", "--output", type=cli_args.output_file, metavar="FIXED.mcap", help="where --salvage writes")
    replay.add_argument("--to-mcap", type=cli_args.output_file, metavar="OUT.mcap",
                        help="convert a .tlog, .ulg or .BIN (re-scored with --rescore) into an MCAP flight log")
    replay.set_defaults(handler=_in_fleet("fleet.cli.replay"))

    calibrate_verb = verbs.add_parser("calibrate", help="fit the vehicle response model to a flight log; write its [dynamics] table")
    calibrate.add_calibrate_arguments(calibrate_verb)
    calibrate_verb.set_defaults(handler=_in_fleet("fleet.cli.calibrate"))

    train = verbs.add_parser("train", help="train MATRS or a baseline on a scenario")
    train.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    train.add_argument("--algo", choices=["matrs", "masac", "fatcritic", "maddpg", "matd3"], default="matrs",
                       help="learner: MATRS (Transformer critic, default), MASAC, FATCRITIC, MADDPG, MATD3")
    train.add_argument("--preset", choices=list(PRESETS), default="paper",
                       help="paper = Table 3 exactly (default); cpu = small, converges on 2 cores; "
                            "cpu-demos = cpu with the planner's demonstrations (RLPD, BC pre-training); "
                            "cpu-dart = cpu-demos with noisy demonstrations (DART) and a longer clone; "
                            "cpu-dart-tuned = cpu-dart demonstrated by the tuned plan (`plan --tune`)")
    train.add_argument("--seed", type=int, default=0, help="seed of networks, exploration and env (default 0)")
    train.add_argument("--episodes", type=cli_args.positive_int, default=None, help="training episodes (default: the preset's)")
    train.add_argument("--out", type=cli_args.output_dir, default=None, metavar="DIR", help="run folder (default runs/ALGO-SCENARIO-PRESET-sSEED)")
    train.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its last.pt")
    train.add_argument("--init", default=None, metavar="CHECKPOINT",
                       help="fine-tune: start the actors from CHECKPOINT (a path or shipped name), e.g. the ideal "
                            "response's policy retrained with --dynamics px4; evaluated first at episode 0")
    train.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    train.add_argument("--stop-after-solved", type=cli_args.non_negative_int, default=None, metavar="EPISODES",
                       help="stop this many episodes after the first 100 %% deterministic evaluation")
    train.add_argument("--threads", type=cli_args.positive_int, default=None, help="torch CPU threads (default: the preset's; cpu 1, paper min(cores, 4))")
    train.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                       help="any other TrainConfig field over the preset's, VALUE as in TOML (e.g. --set actor_lr=3e-5 "
                            "--set critic_warmup_updates=8000); `pydoc policies.config.TrainConfig` lists them")
    _add_dynamics_option(train)
    train.add_argument("--dynamics-spread", type=float, default=None, metavar="FRACTION",
                       help="randomise every training episode's vehicle around --dynamics: s = ±s on dead time and "
                            "lag, ±s/6 on the speed gain, ±2s/3 on the limits (0 <= s < 1; e.g. 0.3)")
    train.set_defaults(handler=_outside_fleet("train"))

    evaluate = verbs.add_parser("eval", help="evaluate a policy deterministically (collection, completion steps, energy)")
    evaluate.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    evaluate.add_argument("--policy", default="default", help="checkpoint path, shipped name, 'default', 'planner' or 'planner-tuned'")
    evaluate.add_argument("--episodes", type=cli_args.positive_int, default=1)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--jitter", type=float, default=0.0, metavar="M", help="± start-position jitter in metres")
    evaluate.add_argument("--json", action="store_true", help="print the result as JSON")
    evaluate.add_argument("--plot", type=cli_args.output_file, default=None, metavar="FILE", help="draw the trajectories (PNG)")
    _add_dynamics_option(evaluate)
    evaluate.set_defaults(handler=_outside_fleet("eval"))

    sweep = verbs.add_parser("sweep", help="train a grid of runs as Ray tasks (resumable) and collect results/")
    sweep.add_argument("config", metavar="CONFIG.toml", help="sweep config (format: `pydoc policies.sweep`)")
    sweep.add_argument("--address", default=None, metavar="ADDRESS",
                       help="submit to this Ray cluster (e.g. auto, ray://head:10001) instead of an embedded local Ray")
    sweep.add_argument("--out", default=None, metavar="OUT", help="run folders go to OUT/runs/RUN-ID (default: the config's sweep.out, else .)")
    sweep.add_argument("--results", type=cli_args.output_dir, default="results", metavar="DIR",
                       help="where runs.csv, runs.md, learning_curves.png go (default results)")
    sweep.set_defaults(handler=_outside_fleet("sweep"))

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Ctrl-C (SIGINT) is how every verb is stopped cleanly (hold, land, save, exit 130), so it
    # must raise KeyboardInterrupt even when we were started with SIGINT ignored, as a shell
    # does for a job it runs in the background (`agrifleet fly … &` in a script, then kill -INT).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args.handler(args) or EXIT_OK)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except entry_points.MissingEntryPointError as exc:
        print(f"error: agrifleet {args.verb}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except ConnectionError as exc:
        # A service the verb needs (an MQTT broker) did not answer: the input was fine.
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:
        if exc.filename is None:
            raise  # not about a path the user gave: a bug, keep its traceback
        # A file or folder the verb could not read or write (full disk, permissions, /proc):
        # the user's problem to fix, so say which path and why, in one line.
        print(f"error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:
        if not is_bad_input(exc):
            raise  # a bug: keep its traceback
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    raise SystemExit(main())
