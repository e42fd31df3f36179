"""Measure the protocol's encodings and the shipped message classes.

1. The two candidate encodings of the bulk arrays: packed ``repeated double``
   versus raw little-endian ``bytes``, for a GainSchedule with N=500 (gains
   500×3×13 + forecast 501×12 doubles) and for a State (12 + 3 + 3 doubles):
   encode time (numpy arrays -> payload), decode time (payload -> numpy
   arrays) and payload size. Both variants are built from the same field
   layout as tloc.proto, differing only in the array fields' type; the
   shipped ``protocol`` dataclasses (packed, with validation) are measured too.
2. The shipped messages the nodes exchange most (State, Command, GainSchedule
   N=300 and 500, Goal): construction (with validation), ``encode()`` and
   ``decode()``; for the messages with a codec of their own (the canonical
   one; GainSchedule's arrays by hand) also the same through protobuf's
   serialiser and parser (``_serialised``, ``_parsed``).

``--against DIR`` loads DIR's ``protocol`` package beside this checkout's and
times part 2 in both, alternating rounds (this, other, other, this, ...), so
that the host's load falls on both alike.

Usage::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_protocol.py [--repeat 11] [--json FILE]
    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_protocol.py --against DIR [--rounds 9]

Prints medians over ``--repeat`` runs of an auto-ranged loop (with
``--against``: medians and minima over the rounds), plus the machine.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import statistics
import sys
import timeit
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from google.protobuf import __version__ as protobuf_version
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.internal import api_implementation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))
import protocol  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

HORIZON = 500
F = descriptor_pb2.FieldDescriptorProto
# name -> (array fields, scalar fields), field numbers in declaration order as in tloc.proto
LAYOUTS: dict[str, tuple[list[str], list[tuple[str, int]]]] = {
    "GainSchedule": (
        ["gains", "forecast"],
        [("id", F.TYPE_UINT64), ("first_tick", F.TYPE_UINT64), ("horizon", F.TYPE_UINT32)],
    ),
    "State": (["x", "bat_position", "bat_velocity"], [("tick", F.TYPE_UINT64), ("sim_time_ns", F.TYPE_INT64)]),
}


def _bench_classes() -> dict[tuple[str, str], Any]:
    """Build message classes for each (layout, encoding) from a schema made in code."""
    file = descriptor_pb2.FileDescriptorProto(name="bench_protocol.proto", package="tloc.bench", syntax="proto3")
    for layout, (arrays, scalars) in LAYOUTS.items():
        for encoding, array_type, label in (
            ("packed", F.TYPE_DOUBLE, F.LABEL_REPEATED),
            ("bytes", F.TYPE_BYTES, F.LABEL_OPTIONAL),
        ):
            message = file.message_type.add(name=f"{layout}{encoding.capitalize()}")
            for name, scalar_type in scalars:
                message.field.add(name=name, number=len(message.field) + 1, type=scalar_type, label=F.LABEL_OPTIONAL)
            for name in arrays:
                message.field.add(name=name, number=len(message.field) + 1, type=array_type, label=label)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {
        (layout, encoding): message_factory.GetMessageClass(
            pool.FindMessageTypeByName(f"tloc.bench.{layout}{encoding.capitalize()}")
        )
        for layout in LAYOUTS
        for encoding in ("packed", "bytes")
    }


def _sample_arrays(rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    return {
        "GainSchedule": {
            "gains": rng.standard_normal((HORIZON, protocol.N_JOINTS, protocol.GAIN_COLUMNS)),
            "forecast": rng.standard_normal((HORIZON + 1, protocol.STATE_DIM)),
        },
        "State": {
            "x": rng.standard_normal(protocol.STATE_DIM),
            "bat_position": rng.standard_normal(protocol.CARTESIAN_DIM),
            "bat_velocity": rng.standard_normal(protocol.CARTESIAN_DIM),
        },
    }


def _codec(
    cls: Any, encoding: str, arrays: dict[str, np.ndarray]
) -> tuple[Callable[[], bytes], Callable[[bytes], object]]:
    """Encode and decode functions for one variant; decode returns the arrays, reshaped."""
    shapes = {name: array.shape for name, array in arrays.items()}

    def encode() -> bytes:
        message = cls(horizon=HORIZON) if "horizon" in cls.DESCRIPTOR.fields_by_name else cls(tick=1, sim_time_ns=1)
        for name, array in arrays.items():
            if encoding == "packed":
                getattr(message, name).extend(array.ravel().tolist())  # tolist: ~2x faster than from numpy
            else:
                setattr(message, name, array.astype("<f8", copy=False).tobytes())
        return message.SerializeToString()

    def decode(data: bytes) -> dict[str, np.ndarray]:
        message = cls.FromString(data)
        if encoding == "packed":
            return {
                name: np.asarray(getattr(message, name), dtype=np.float64).reshape(shape)
                for name, shape in shapes.items()
            }
        return {
            name: np.frombuffer(getattr(message, name), dtype="<f8").reshape(shape) for name, shape in shapes.items()
        }

    return encode, decode


def _protocol_codec(
    arrays: dict[str, dict[str, np.ndarray]], layout: str
) -> tuple[Callable[[], bytes], Callable[[bytes], object]]:
    """The shipped dataclasses: packed, with validation, header and all fields."""
    header = protocol.Header(robot="doggy", publisher="bench", sequence=1)
    if layout == "GainSchedule":
        timing = protocol.OptimiserTiming(
            forecast_ms=1.0, linearise_ms=2.0, discretise_ms=3.0, dp_ms=4.0, total_ms=10.0
        )
        cls: type[protocol.Message] = protocol.GainSchedule
        kwargs = dict(id=1, first_tick=0, goal_id=1, timing=timing, **arrays[layout])
    else:
        cls = protocol.State
        kwargs = dict(tick=1, sim_time_ns=1, **arrays[layout])

    def encode() -> bytes:
        return cls(header=header, **kwargs).encode()

    return encode, cls.decode


def _shipped_cases(module: ModuleType) -> dict[str, tuple[type, dict[str, Any]]]:
    """Per case, a message class of ``module`` (a protocol package) and its constructor arguments."""
    rng = np.random.default_rng(1)
    header = module.Header(robot="doggy", publisher="bench", sequence=41_000, run_id=0x5EED_0F_70C)
    timing = module.OptimiserTiming(forecast_ms=1.0, linearise_ms=2.0, discretise_ms=3.0, dp_ms=4.0, total_ms=10.0)
    cases: dict[str, tuple[type, dict[str, Any]]] = {
        "State": (module.State, dict(header=header, tick=41_000, sim_time_ns=41_000_000_000, x=rng.standard_normal(12),
                                     bat_position=rng.standard_normal(3), bat_velocity=rng.standard_normal(3), impacts=1)),
        "Command": (module.Command, dict(header=header, tick=41_000, torque=rng.standard_normal(3), gain_schedule_id=820)),
    }
    for n in (300, 500):
        cases[f"GainSchedule N={n}"] = (module.GainSchedule, dict(
            header=header, id=820, first_tick=41_000, gains=rng.standard_normal((n, 3, 13)),
            forecast=rng.standard_normal((n + 1, 12)), goal_id=3, timing=timing))
    cases["Goal"] = (module.Goal, dict(header=header, id=3, position=rng.standard_normal(3), velocity=rng.standard_normal(3),
                                       hit_time_ns=42_000_000_000, q_p=1e4, q_v=1e2, q_vib=1.0, r_tau=1e-3, revision=2))
    return cases


def _shipped_timings(cls: type, kwargs: dict[str, Any], time_us: Callable[[Callable[[], object]], float]) -> dict[str, Any]:
    """build / encode / decode [µs] of one message; the protobuf path too where a codec of its own stands in for it."""
    message = cls(**kwargs)
    data = message.encode()
    row: dict[str, Any] = {"size_bytes": len(data), "build_us": time_us(lambda: cls(**kwargs)),
                           "encode_us": time_us(message.encode), "decode_us": time_us(lambda: cls.decode(data))}
    if getattr(cls, "_CANONICAL", None) is not None or getattr(cls, "_ARRAYS_BY_HAND", False):
        row["encode_protobuf_us"] = time_us(message._serialised)
        row["decode_protobuf_us"] = time_us(lambda: cls._parsed(data))
    return row


def run_shipped(repeat: int) -> list[dict[str, Any]]:
    """Part 2: this checkout's shipped messages."""
    return [{"message": name, **_shipped_timings(cls, kwargs, lambda f: _median_us(f, repeat))}
            for name, (cls, kwargs) in _shipped_cases(protocol).items()]


def _load_protocol(checkout: Path) -> ModuleType:
    """``checkout``'s protocol package, importable beside this one (as "protocol_against")."""
    package = checkout / "protocol"
    spec = importlib.util.spec_from_file_location("protocol_against", package / "__init__.py",
                                                  submodule_search_locations=[str(package)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["protocol_against"] = module
    spec.loader.exec_module(module)
    return module


def alternate(against: Path, rounds: int) -> dict[str, dict[str, dict[str, float]]]:
    """Part 2 in this checkout and in ``against``, rounds alternating; per case and timing the median and
    minimum over the rounds [µs] of each. The two must write the same bytes."""
    modules = {"this": protocol, "other": _load_protocol(against)}
    cases = {side: _shipped_cases(module) for side, module in modules.items()}
    for name, (cls, kwargs) in cases["this"].items():
        other_cls, other_kwargs = cases["other"][name]
        assert cls(**kwargs).encode() == other_cls(**other_kwargs).encode(), f"{name}: the checkouts encode differently"
    samples: dict[str, dict[str, dict[str, list[float]]]] = {side: {} for side in modules}
    for r in range(rounds):
        for side in ("this", "other") if r % 2 == 0 else ("other", "this"):
            for name, (cls, kwargs) in cases[side].items():
                row = _shipped_timings(cls, kwargs, lambda f: _fastest_us(f))
                for key, value in row.items():
                    if key.endswith("_us"):
                        samples[side].setdefault(name, {}).setdefault(key, []).append(value)
    return {side: {name: {key: {"median": statistics.median(v), "min": min(v)} for key, v in timings.items()}
                   for name, timings in by_name.items()} for side, by_name in samples.items()}


def _fastest_us(function: Callable[[], object]) -> float:
    """The fastest of three auto-ranged loops [µs per call]: one sample of a round."""
    return _loop_us(function, 3, min)


def _median_us(function: Callable[[], object], repeat: int) -> float:
    """Median over ``repeat`` runs of the per-call time [µs] of an auto-ranged loop."""
    return _loop_us(function, repeat, statistics.median)


def _loop_us(function: Callable[[], object], repeat: int, statistic: Callable[[list[float]], float]) -> float:
    """``statistic`` over ``repeat`` runs of an auto-ranged loop of ``function``, per call [µs]."""
    timer = timeit.Timer(function)
    loops, _ = timer.autorange()
    return statistic(timer.repeat(repeat=repeat, number=loops)) / loops * 1e6


def _machine() -> dict[str, Any]:
    return machine() | {"protobuf": f"{protobuf_version} ({api_implementation.Type()})"}


def run(repeat: int) -> dict[str, Any]:
    """Measure every (message, variant) and return the results and the machine."""
    arrays = _sample_arrays(np.random.default_rng(0))
    classes = _bench_classes()
    results = []
    for layout in LAYOUTS:
        codecs = {
            variant: _codec(classes[(layout, variant)], variant, arrays[layout]) for variant in ("packed", "bytes")
        }
        codecs["protocol (packed, validated)"] = _protocol_codec(arrays, layout)
        for variant, (encode, decode) in codecs.items():
            data = encode()
            results.append(
                {
                    "message": layout,
                    "variant": variant,
                    "size_bytes": len(data),
                    "encode_us": _median_us(encode, repeat),
                    "decode_us": _median_us(functools.partial(decode, data), repeat),
                }
            )
    return {"machine": _machine(), "repeat": repeat, "horizon": HORIZON, "results": results, "shipped": run_shipped(repeat)}


def _print(report: dict[str, Any]) -> None:
    for key, value in report["machine"].items():
        print(f"{key:>9}: {value}")
    print(f"medians of {report['repeat']} runs; GainSchedule N={report['horizon']}\n")
    print(f"{'message':<13} {'variant':<29} {'size [B]':>9} {'encode [µs]':>12} {'decode [µs]':>12}")
    for row in report["results"]:
        sizes = f"{row['message']:<13} {row['variant']:<29} {row['size_bytes']:>9}"
        print(f"{sizes} {row['encode_us']:>12.1f} {row['decode_us']:>12.1f}")
    print("\nshipped messages [µs] (protobuf: the same through protobuf's serialiser / parser)")
    print(f"{'message':<19} {'size [B]':>9} {'build':>8} {'encode':>8} {'decode':>8} {'protobuf enc':>13} {'protobuf dec':>13}")
    for row in report["shipped"]:
        protobuf = f"{row['encode_protobuf_us']:>13.1f} {row['decode_protobuf_us']:>13.1f}" if "encode_protobuf_us" in row else ""
        print(f"{row['message']:<19} {row['size_bytes']:>9} {row['build_us']:>8.1f} {row['encode_us']:>8.1f} "
              f"{row['decode_us']:>8.1f} {protobuf}")


def _print_alternating(result: dict[str, Any], rounds: int) -> None:
    print(f"this checkout (this) against --against (other), {rounds} alternating rounds [µs]: median (fastest)")
    for name, timings in result["this"].items():
        for key, this in timings.items():
            other = result["other"][name].get(key)
            against = f"{other['median']:8.2f} ({other['min']:7.2f})" if other else f"{'-':>8} {'':9}"
            print(f"{name:<19} {key.removesuffix('_us'):<15} this {this['median']:8.2f} ({this['min']:7.2f})   other {against}")


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser("Benchmark the tloc protocol's encodings and message classes.")
    parser.add_argument("--repeat", type=count(), default=11, help="timed runs per case (default 11)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--against", type=Path, metavar="DIR", help="compare the shipped messages with DIR's, alternating")
    parser.add_argument("--rounds", type=count(), default=9, help="alternating rounds with --against (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.against is not None and not (args.against / "protocol" / "__init__.py").is_file():
        parser.error(f"--against: expected a checkout with a protocol package, got {args.against}")
    if args.against is not None:
        report = {"machine": _machine(), "against": str(args.against), "rounds": args.rounds,
                  "alternating_us": alternate(args.against, args.rounds)}
        _print_alternating(report["alternating_us"], args.rounds)
    else:
        report = run(args.repeat)
        _print(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
