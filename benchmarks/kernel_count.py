"""Kernels a TRPO step launches: counted in the compiled program of a policy phase, no GPU needed.

    python -m benchmarks.kernel_count                                  # L1-MB-TRPO HalfCheetah, the paper's sizes
    python -m benchmarks.kernel_count --env swimmer --algo olbo        # OLBO's joint phase
    python -m benchmarks.kernel_count --small                          # the smoke preset

The phase's program (:meth:`olbo_jax.sweep.Sweep.program`) is lowered and compiled for this machine's
backend, and its optimised HLO is read back as text. A *kernel* is an instruction the runtime executes as
one launch: a fusion, a custom call (cuBLAS, threefry on a GPU), a ``dot``, a ``copy`` and any other
unfused op; tuples, ``get-tuple-element``, bitcasts, constants and parameters are free. A ``while`` costs
its trip count times its body and condition (on a GPU each trip also returns its predicate to the host),
a ``conditional`` its costliest branch, a ``call`` its callee. Trip counts come from XLA's
``known_trip_count``; loops whose count depends on the data are named by the function of ours that built
them (the HLO's stack frames) and assumed to run :data:`ASSUMED_TRIPS` times (CG its ``cg_iters``; the line
search and the baseline's retried solve once: the full step accepted, the first solve finite).

A *TRPO step* is one trip of the phase's outer scan of ``trpo_iters_per_stage`` (OLBO's joint phase: of its
rounds' TRPO loop). Rows (JSON) give the kernels and loop trips per step and, per loop, its kernels per trip.
On the CPU, XLA runs threefry as loops of rounds where a GPU runs one custom call, and fuses differently:
the counts are a proxy for a GPU's, compared before and after a change on the same backend.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.common import Recorder

FREE = frozenset({
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "opt-barrier",
    "add-dependency", "partition-id", "replica-id", "copy-done", "async-done", "all-reduce-done",
    "send-done", "recv-done",
})

# loops of data-dependent length, by the function that builds them: assumed trips (``None``: the config's cg_iters)
ASSUMED_TRIPS = {"conjugate_gradient": None, "line_search": 1, "baseline_fit": 1}


@dataclass
class Instr:
    name: str
    opcode: str
    calls: dict[str, list[str]]
    trips: int | None
    frame: int | None
    op_name: str


@dataclass
class Module:
    computations: dict[str, list[Instr]]
    entry: str
    functions: dict[int, str] = field(default_factory=dict)  # stack frame id -> innermost function of ours

    def label(self, ins: Instr) -> str:
        where = self.functions.get(ins.frame, "?")
        rng = re.search(r"_threefry|_randint|_normal|_uniform", ins.op_name)
        return f"{where} [rng]" if rng else where


_HEADER = re.compile(r"^(ENTRY )?%?([\w.\-]+) .*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = ")
_CALLS = re.compile(r"\b(condition|body|calls|to_apply|true_computation|false_computation)=%?([\w.\-]+)")
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
_FRAME = re.compile(r"stack_frame_id=(\d+)")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def _opcode(rest: str) -> str:
    """The opcode after an instruction's ``=``: its type (a tuple type nests parentheses) comes first."""
    i = 0
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                break
        i += 1
    else:
        i = rest.index(" ")
    rest = rest[i:].lstrip()
    return rest[: rest.index("(")]


def _tables(lines: list[str]) -> dict[int, str]:
    """Stack frame id -> the innermost function of a file of ours (``olbo_jax/``) on it, from the module's
    ``FileNames``, ``FunctionNames``, ``FileLocations`` and ``StackFrames`` tables."""
    tables: dict[str, dict[int, str]] = {}
    current = None
    for line in lines:
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = tables.setdefault(line, {})
        elif current is not None and line.strip():
            key, _, value = line.partition(" ")
            if not key.isdigit():
                current = None
                continue
            current[int(key)] = value.strip().strip('"')
        elif not line.strip():
            current = None
    files, funcs = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locations = {}
    for k, v in tables.get("FileLocations", {}).items():
        f = dict(kv.split("=") for kv in v.strip("{}").split())
        locations[k] = (files.get(int(f["file_name_id"]), ""), funcs.get(int(f["function_name_id"]), "?"))
    frames = {}
    for k, v in tables.get("StackFrames", {}).items():
        f = dict(kv.split("=") for kv in v.strip("{}").split())
        frames[k] = (int(f["file_location_id"]), int(f["parent_frame_id"]))
    out = {}
    for k in frames:
        frame, seen = k, set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            loc, parent = frames[frame]
            path, func = locations.get(loc, ("", "?"))
            if "olbo_jax/" in path:
                out[k] = func
                break
            frame = parent
    return out


def parse(text: str) -> Module:
    """The computations of an optimised HLO module's text (``compiled.as_text()``)."""
    lines = text.splitlines()
    computations: dict[str, list[Instr]] = {}
    entry, current = None, None
    for line in lines:
        if current is None:
            m = _HEADER.match(line)
            if m and not line.startswith(" "):
                current = computations.setdefault(m.group(2), [])
                if m.group(1):
                    entry = m.group(2)
            continue
        if line.startswith("}"):
            current = None
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        rest = line[m.end():]
        calls: dict[str, list[str]] = {}
        for kind, name in _CALLS.findall(rest):
            calls.setdefault(kind, []).append(name)
        b = _BRANCHES.search(rest)
        if b:
            calls["branches"] = [s.strip().lstrip("%") for s in b.group(1).split(",")]
        trip, frame, op = _TRIP.search(rest), _FRAME.search(rest), _OP_NAME.search(rest)
        current.append(Instr(m.group(1), _opcode(rest), calls, int(trip.group(1)) if trip else None,
                             int(frame.group(1)) if frame else None, op.group(1) if op else ""))
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return Module(computations, entry, _tables(lines))


@dataclass
class Count:
    kernels: int = 0
    trips: int = 0  # while-loop iterations


def count(module: Module, computation: str, *, cg_iters: int, loops: dict | None = None, scale: int = 1) -> Count:
    """Kernels and loop trips of one execution of ``computation``; ``loops`` (if given) collects, per loop
    label, ``{"trips", "kernels_per_trip", "kernels"}`` summed over executions (``scale`` of them)."""
    total = Count()
    for ins in module.computations[computation]:
        if ins.opcode == "while":
            trips = ins.trips
            label = module.label(ins)
            if trips is None:
                assumed = next((v for k, v in ASSUMED_TRIPS.items() if label.startswith(k)), 1)
                trips = cg_iters if assumed is None else assumed
            one = Count()
            for part in (*ins.calls.get("body", []), *ins.calls.get("condition", [])):
                c = count(module, part, cg_iters=cg_iters, loops=loops, scale=scale * trips)
                one.kernels += c.kernels
                one.trips += c.trips
            total.kernels += trips * one.kernels
            total.trips += trips * (1 + one.trips)
            if loops is not None:
                entry = loops.setdefault(label, {"trips": 0, "kernels_per_trip": 0, "kernels": 0, "known": ins.trips is not None})
                entry["trips"] += scale * trips
                entry["kernels_per_trip"] = max(entry["kernels_per_trip"], one.kernels)
                entry["kernels"] += scale * trips * one.kernels
        elif ins.opcode == "conditional":
            branches = [count(module, b, cg_iters=cg_iters, loops=None) for b in
                        ins.calls.get("branches", []) + ins.calls.get("true_computation", []) + ins.calls.get("false_computation", [])]
            worst = max(branches, key=lambda c: c.kernels, default=Count())
            total.kernels += 1 + worst.kernels
            total.trips += worst.trips
        elif ins.opcode == "call":
            for callee in ins.calls.get("to_apply", []) + ins.calls.get("calls", []):
                c = count(module, callee, cg_iters=cg_iters, loops=loops, scale=scale)
                total.kernels += c.kernels
                total.trips += c.trips
        elif ins.opcode not in FREE:
            total.kernels += 1
    return total


def step_loop(module: Module, trips: int) -> Instr:
    """The outermost ``while`` of ``trips`` known trips: the phase's scan over its TRPO steps."""
    pending, seen = [module.entry], set()
    while pending:  # breadth first: the outermost such loop
        name = pending.pop(0)
        if name in seen:
            continue
        seen.add(name)
        for ins in module.computations[name]:
            if ins.opcode == "while" and ins.trips == trips:
                return ins
            if ins.opcode in ("while", "call", "conditional"):
                pending.extend(c for cs in ins.calls.values() for c in cs)
    raise ValueError(f"no loop of {trips} trips in the program")


def per_step(text: str, *, steps: int, cg_iters: int) -> dict:
    """Kernels and loop trips of one TRPO step (one trip of the loop of ``steps`` trips), by loop."""
    module = parse(text)
    loop = step_loop(module, steps)
    loops: dict = {}
    one = Count()
    for part in (*loop.calls.get("body", []), *loop.calls.get("condition", [])):
        c = count(module, part, cg_iters=cg_iters, loops=loops)
        one.kernels += c.kernels
        one.trips += c.trips
    whole = count(module, module.entry, cg_iters=cg_iters)
    static = {op: sum(i.opcode == op for instrs in module.computations.values() for i in instrs)
              for op in ("fusion", "custom-call", "while", "dot")}
    by_loop = sorted(({"loop": k, **v} for k, v in loops.items()), key=lambda r: -r["kernels"])
    return {"kernels_per_step": one.kernels, "loop_trips_per_step": one.trips, "kernels_phase": whole.kernels,
            "outside_steps": whole.kernels - steps * one.kernels, "static": static, "loops": by_loop}


def phase_text(config, phase: str = "policy") -> str:
    """The optimised HLO text of ``config``'s phase program for one run, compiled for the default backend."""
    import jax
    import numpy as np

    from olbo_jax.sweep import Sweep

    sweep = Sweep(config)
    program = sweep.program(phase)
    return program.lower(sweep.abstract_state(), sweep.hparams, np.int32(0)).compile().as_text()


def steps_of(config) -> int:
    """The trips of the policy phase's loop of TRPO steps: MB-TRPO's ``trpo_iters_per_stage``, OLBO's joint
    phase's ``olbo_trpo_steps`` per round."""
    return config.olbo_trpo_steps if config.algo == "olbo" else config.trpo_iters_per_stage


def main(argv=None) -> list[dict]:
    from olbo_jax import config as cfg

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--algo", default="l1-mb-trpo")
    p.add_argument("--small", action="store_true", help="the smoke preset")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="config overrides (Python literals), e.g. trpo_fused_gae=True")
    p.add_argument("--out", type=Path, default=None, help="append the row to this JSON-lines file")
    p.add_argument("--top", type=int, default=8, help="loops listed")
    args = p.parse_args(argv)
    import ast

    import jax

    overrides = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in args.set)}
    if args.algo == "olbo":
        overrides.setdefault("warmup_stages", 0)
    config = cfg.make_config(args.env, args.algo, "smoke" if args.small else "paper", seeds=(0,), **overrides)
    row = {"env": args.env, "algo": args.algo, "preset": config.preset, "overrides": args.set,
           "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
           **per_step(phase_text(config), steps=steps_of(config), cg_iters=config.cg_iters)}
    row["loops"] = row["loops"][: args.top]
    return [Recorder(args.out, echo=lambda r: json.dumps(r, indent=1)).write(row)]


if __name__ == "__main__":
    main()
