"""Measure the two candidate encodings of the protocol's bulk arrays.

Packed ``repeated double`` versus raw little-endian ``bytes``, for a
GainSchedule with N=500 (gains 500×3×13 + forecast 501×12 doubles) and for a
State (12 + 3 + 3 doubles): encode time (numpy arrays -> payload), decode
time (payload -> numpy arrays) and payload size. Both variants are built
from the same field layout as tloc.proto, differing only in the array
fields' type; the shipped ``protocol`` dataclasses (packed, with
validation) are measured too.

Usage::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_protocol.py [--repeat 11] [--json FILE]

Prints medians over ``--repeat`` runs of an auto-ranged loop, plus the machine.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import __version__ as protobuf_version
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.internal import api_implementation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
import protocol  # noqa: E402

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


def _median_us(function: Callable[[], object], repeat: int) -> float:
    """Median over ``repeat`` runs of the per-call time [µs] of an auto-ranged loop."""
    timer = timeit.Timer(function)
    loops, _ = timer.autorange()
    return statistics.median(timer.repeat(repeat=repeat, number=loops)) / loops * 1e6


def _machine() -> dict[str, Any]:
    model = "unknown"
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "protobuf": f"{protobuf_version} ({api_implementation.Type()})",
    }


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
    return {"machine": _machine(), "repeat": repeat, "horizon": HORIZON, "results": results}


def _print(report: dict[str, Any]) -> None:
    for key, value in report["machine"].items():
        print(f"{key:>9}: {value}")
    print(f"medians of {report['repeat']} runs; GainSchedule N={report['horizon']}\n")
    print(f"{'message':<13} {'variant':<29} {'size [B]':>9} {'encode [µs]':>12} {'decode [µs]':>12}")
    for row in report["results"]:
        sizes = f"{row['message']:<13} {row['variant']:<29} {row['size_bytes']:>9}"
        print(f"{sizes} {row['encode_us']:>12.1f} {row['decode_us']:>12.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Benchmark packed vs bytes encodings of the tloc bulk arrays.")
    parser.add_argument("--repeat", type=int, default=11, help="timed runs per case (default 11)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args(argv)
    report = run(args.repeat)
    _print(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
