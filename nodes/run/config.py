"""One run configuration: the scenario with every option resolved, the robot, the plant's parameters, the run id.

launch resolves its command line into one :class:`RunConfig`, writes it into
the run's log folder (``run-config.json``), hands every node it starts
``--config <that file>`` and serves it on the bus (the Zenoh queryable
``tloc/<robot>/config``). A node started by hand takes the same file, or,
given only ``--connect``, fetches it from the bus: plant, firmware and
optimiser read mode, latency and settings from one place, so they cannot
disagree.

The file carries the nominal parameter file's text (the controller's model)
and, with ``launch.py --params``, the plant's: a node on another host runs
with exactly the robot launch's host has, whatever its own checkout holds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from nodes.bus.transport import BusConfig, bus_config_from_args
from tloc_core.params import Parameters, parameters_from_dict
from tloc_core.scenario import Scenario, default_latency_ms, scenario_from_dict, scenario_to_dict

__all__ = ["CONFIG_FILE", "RunConfig", "RunConfigError", "config_key", "resolve", "add_config_arguments",
           "load_run_config", "serve_run_config", "fetch_run_config", "node_config", "nominal_parameters_text"]

CONFIG_FILE = "run-config.json"
FORMAT = 1


class RunConfigError(ValueError):
    """A run configuration that cannot be read, fetched or used: one line saying which and why."""


def config_key(robot: str) -> str:
    """Where launch serves the run configuration (``*`` for any robot)."""
    return f"tloc/{robot}/config"


def nominal_parameters_text() -> str:
    """The packaged parameter file (the nominal robot every controller models)."""
    return resources.files("tloc_core").joinpath("data/doggy.toml").read_text(encoding="utf-8")


def _parameters(text: str, what: str) -> Parameters:
    try:
        return parameters_from_dict(tomllib.loads(text))
    except (tomllib.TOMLDecodeError, ValueError, KeyError, TypeError) as error:
        raise RunConfigError(f"{what}: {error}") from None


@dataclass(frozen=True)
class RunConfig:
    """Everything the nodes of one run share.

    Attributes:
        scenario: the scenario, options applied; its ``latency_ms`` is resolved (never None); its
            ``params`` are the nominal robot of ``nominal_params_toml``.
        robot: robot name: every key is under ``tloc/<robot>/``.
        nominal_params_toml: text of the parameter file the controller models.
        plant_params_toml: text of the plant's parameter file, or None: the plant is the nominal robot.
        run_id: the run every message header carries (a random uint64 launch draws; 0: none).
    """

    scenario: Scenario
    robot: str
    nominal_params_toml: str
    plant_params_toml: str | None = None
    run_id: int = 0

    def __post_init__(self) -> None:
        if self.scenario.latency_ms is None:
            raise ValueError("scenario.latency_ms: expected it resolved (resolve() does), got None")

    @property
    def mode(self) -> str:
        """"lockstep" or "realtime"."""
        return self.scenario.mode

    @property
    def latency_ms(self) -> int:
        """D [ms]: a schedule built from State(k) applies from k + D."""
        return int(self.scenario.latency_ms)  # type: ignore[arg-type]

    @property
    def settings(self):
        """The optimiser's settings (tloc_core.optimiser.OptimiserSettings)."""
        return self.scenario.settings

    @property
    def params(self) -> Parameters:
        """The nominal robot, timing and weights: the controller's model."""
        return self.scenario.params

    def plant_params(self) -> Parameters:
        """The plant's robot and friction: ``plant_params_toml``'s, or the nominal ones."""
        if self.plant_params_toml is None:
            return self.params
        return _parameters(self.plant_params_toml, "plant parameters")

    def to_json(self) -> str:
        return json.dumps({
            "format": FORMAT,
            "run_id": self.run_id,
            "robot": self.robot,
            "scenario_name": self.scenario.name,
            "scenario": scenario_to_dict(self.scenario),
            "nominal_params_toml": self.nominal_params_toml,
            "plant_params_toml": self.plant_params_toml,
        }, indent=2)

    @classmethod
    def from_json(cls, text: str, source: str) -> RunConfig:
        """The configuration ``to_json`` wrote; RunConfigError naming ``source`` and the key otherwise."""
        try:
            data: dict[str, Any] = json.loads(text)
            if data.get("format") != FORMAT:
                raise ValueError(f"format: expected {FORMAT}, got {data.get('format')!r}")
            params = _parameters(data["nominal_params_toml"], "nominal_params_toml")
            sc = scenario_from_dict(data["scenario_name"], data["scenario"], params)
            if sc.latency_ms is None:
                raise ValueError("scenario.latency_ms: missing; expected the resolved latency")
            return cls(scenario=sc, robot=data["robot"], nominal_params_toml=data["nominal_params_toml"],
                       plant_params_toml=data.get("plant_params_toml"), run_id=data.get("run_id", 0))
        except KeyError as error:
            raise RunConfigError(f"{source}: {error.args[0]}: missing") from None
        except (ValueError, TypeError, AttributeError) as error:
            raise RunConfigError(f"{source}: {error}") from None


def resolve(sc: Scenario, *, robot: str, plant_params_path: Path | None = None, run_id: int = 0) -> RunConfig:
    """The run configuration of a scenario (options already applied): latency resolved for its mode.

    Raises RunConfigError for a plant parameter file that cannot be read, and for a scenario the stack
    cannot play (Monte Carlo: many plants, in-process only).
    """
    if sc.monte_carlo is not None:
        raise RunConfigError(f"{sc.name}: a Monte Carlo scenario runs many plants, in-process only "
                             f"(python -m nodes.experiments {sc.name}); the stack runs one plant (--params FILE)")
    plant_text = None
    if plant_params_path is not None:
        try:
            plant_text = Path(plant_params_path).read_text(encoding="utf-8")
        except OSError as error:
            raise RunConfigError(f"--params: {error}") from None
        _parameters(plant_text, str(plant_params_path))  # a bad file fails here, not in the plant
    latency = default_latency_ms(sc.mode) if sc.latency_ms is None else sc.latency_ms
    return RunConfig(scenario=dataclasses.replace(sc, latency_ms=latency), robot=robot,
                     nominal_params_toml=nominal_parameters_text(), plant_params_toml=plant_text, run_id=run_id)


# ----------------------------------------------------------------- for nodes

def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("run configuration (one for all nodes of a run)")
    group.add_argument("--config", type=Path, metavar="FILE",
                       help=f"the run configuration launch writes (<run dir>/{CONFIG_FILE}); without it, fetched "
                            "from the bus (tloc/<robot>/config, served by launch), so that --connect ENDPOINT is all "
                            "a node on another host needs")
    group.add_argument("--config-timeout-s", type=float, default=60.0,
                       help="without --config: wait this long for launch to answer (default: %(default)s)")


def load_run_config(path: Path) -> RunConfig:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as error:
        raise RunConfigError(f"--config: {error}") from None
    return RunConfig.from_json(text, str(path))


def serve_run_config(session, config: RunConfig):
    """Answer ``tloc/<robot>/config`` on a Zenoh session with the run configuration (what nodes started with only
    --connect ask); the queryable, to undeclare at the end."""
    payload = config.to_json().encode()
    return session.declare_queryable(config_key(config.robot), lambda query: query.reply(query.key_expr, payload))


def fetch_run_config(bus: BusConfig, robot: str | None, timeout_s: float) -> RunConfig:
    """Ask the bus for ``tloc/<robot>/config`` (any robot if None) until launch answers or ``timeout_s`` passes.

    ``bus``: the asking process's bus; the question goes out on a session of its own that only connects (the
    process's may listen on a fixed port, which only one session can hold), as a client of the peers it connects
    to: a peer session would be linked to by every node of a running stack, each in its own process (with a
    nodes.disturb joining realtime batting so, ticks were missed in 6 of 8 runs). Several robots answering
    without a ``robot`` is an error naming them.
    """
    import zenoh

    zenoh_config = dataclasses.replace(bus, listen=(), client=bool(bus.connect)).zenoh_config()
    zenoh_config.insert_json5("listen/endpoints", "[]")  # a peer (nothing to connect to) would listen by default
    with zenoh.open(zenoh_config) as session:
        return _ask(session, robot, time.monotonic() + timeout_s, timeout_s)


def _ask(session, robot: str | None, deadline: float, timeout_s: float) -> RunConfig:
    while True:
        answers = {}
        for reply in session.get(config_key(robot or "*"), timeout=min(2.0, max(0.1, timeout_s))):
            if reply.ok is not None:
                answers[str(reply.ok.key_expr)] = reply.ok.payload.to_bytes().decode("utf-8", errors="replace")
        if len(answers) > 1:
            robots = sorted(key.split("/")[1] for key in answers)
            raise RunConfigError(f"several runs answer on this bus (robots {robots}); name one with --robot")
        if answers:
            (key, text), = answers.items()
            return RunConfig.from_json(text, f"the run configuration on {key}")
        if time.monotonic() > deadline:
            raise RunConfigError(f"no run configuration on {config_key(robot or '*')} within {timeout_s:.0f} s: "
                                 "is launch running, and is --connect its endpoint?")
        time.sleep(0.2)


def node_config(args: argparse.Namespace) -> tuple[RunConfig, BusConfig]:
    """A node's run configuration (``--config FILE``, else from the bus) and its bus, on the configuration's robot
    (and, for a configuration from the bus, following launch: see BusConfig.follow_launch).

    A ``--robot`` that names another robot than the configuration's is a RunConfigError.
    """
    asked = bus_config_from_args(args)
    if args.config is not None:
        config = load_run_config(args.config)
    else:
        config = fetch_run_config(asked, args.robot, args.config_timeout_s)
    if args.robot is not None and args.robot != config.robot:
        raise RunConfigError(f"--robot {args.robot!r}: the run configuration is robot {config.robot!r}")
    if args.run_id and args.run_id != config.run_id:
        raise RunConfigError(f"--run-id {args.run_id}: the run configuration is run {config.run_id}")
    # A node that had its configuration from the bus joined a run from elsewhere: it ends with launch.
    return config, dataclasses.replace(asked, robot=config.robot, run_id=config.run_id, follow_launch=args.config is None)
