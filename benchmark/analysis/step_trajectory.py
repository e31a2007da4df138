"""How a policy's noise-free rollout depends on the physics step and the integrator:
`python -m benchmark.analysis.step_trajectory`.

    python -m benchmark.analysis.step_trajectory [--policy hand_tuned@v2 | <params file>] [--physics v2]
        [--duration 2] [--cells Euler:0.0005:4 Euler:0.00025:8 Euler:0.000125:16]
        [--reference Euler:0.0000625:32] [--windows 0.05 0.5 1 2] [--out results/physics_v2/step_trajectory.json]

The trajectory-level companion of benchmark.analysis.convergence (which compares outcome
statistics over noisy rollouts). The details: HELP (`--help`).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.analysis.convergence import resolve_policy
from benchmark.cli import argparse_command, check_writable
from benchmark.common import machine, write_json
from envs.config import DEFAULT_PHYSICS, INTEGRATORS, PHYSICS_VERSIONS, physics_configs
from envs.simulate import Simulator

#: the command's --help: what it runs, compares, refuses and writes
HELP = """One policy, one noise-free set-up (no set-up noise: seeds=None), rolled out for `--duration`
s on the physics version with its integrator, physics.timestep and physics.substeps replaced per
cell. A cell is integrator:timestep:substeps (timestep in s), e.g. Euler:0.0005:4 (v2's own) or
Euler:0.0000625:32; timestep x substeps must be the version's 2 ms control tick, so that every cell
runs the same controller (the reference is held over a tick; under controller.loop=torque_hold
the torque too) and only the integration of the physics changes. The rollouts run to the end
(no early stop at a drop) on one thread.

At the end of every control tick (every substeps-th physics step) the command takes the arm's
joint angles and the two balls' centres, and reports per cell the largest |joint angle
difference| (rad, over the 4 joints) and the largest |ball position difference| (m, over both
balls and the 3 axes) against the reference cell, over each window t <= w of --windows (those
beyond --duration are left out; the whole duration is always one), and the same between every
two successive timesteps of one integrator (coarser against finer). From three successive
timesteps of one integrator with one step ratio r, the observed order of convergence is
log(e1 / e2) / log(r) of the two pair differences (log2 for halvings), and likewise from the
cells' differences to the reference. The task is chaotic: once a catch or a drop differs, the
differences saturate and say nothing about the order; the short windows do. Each cell also has
the rollout's juggling duration and catches and its wall time (one thread; other processes on
the machine slow it alike for all cells, see machine.load_average_at_start).

The default cells are Euler at 0.5 (v2's own), 0.25 and 0.125 ms, and the reference is Euler at
0.0625 ms x 32, one halving below the finest cell. Euler converges to first order (each halving
of the step halves the successive differences, until the trajectories part at a contact), so a
cell's difference to the reference goes as h - 0.0625 ms, and the orders from the reference are
log2((h1 - 0.0625) / (h2 - 0.0625)): 1.22 for 0.5 > 0.25 ms and 1.58 for 0.25 > 0.125 ms, not 1.
With --cells given and no --reference, the reference is the finest timestep of --cells; a
--reference that is not one of the cells is added to them. Every integrator runs under either
controller: under controller.loop=torque_hold every RK4 stage of a tick's steps sees the torque
computed at the tick's start (envs.torque_hold counts the steps).

Errors name the option and what it allows, on one line (exit status 2), before any simulation.
Writes --out: the command, the machine, the policy vector, every cell's numbers, the pairs and
the orders.
"""

DEFAULT_CELLS = ("Euler:0.0005:4", "Euler:0.00025:8", "Euler:0.000125:16")
#: the reference of the default cells: Euler at 1/32 of the 2 ms tick, one halving below the finest cell
DEFAULT_REFERENCE = "Euler:0.0000625:32"
DEFAULT_WINDOWS = (0.05, 0.5, 1.0, 2.0)
#: the longest --duration (s): every physics step's state is recorded (32 substeps x 10 s is 160k)
MAX_DURATION = 10.0


@dataclass(frozen=True)
class Cell:
    integrator: str
    timestep: float
    substeps: int

    @property
    def key(self) -> str:
        return f"{self.integrator}|{self.timestep:g}|{self.substeps}"

    @property
    def label(self) -> str:
        return f"{self.integrator} {self.timestep * 1e3:g} ms x {self.substeps}"


def parse_cell(spec: str, field: str, tick: float) -> Cell:
    """The Cell of 'integrator:timestep:substeps'; SystemExit naming `field` and the allowed values."""
    parts = [x.strip() for x in str(spec).split(":")]
    if len(parts) != 3:
        raise SystemExit(f"{field} {spec!r} must be integrator:timestep:substeps (e.g. Euler:0.0005:4)")
    integ, dt_s, sub_s = parts
    if integ not in INTEGRATORS:
        raise SystemExit(f"{field} {spec!r}: the integrator must be one of {list(INTEGRATORS)} (got {integ!r})")
    try:
        dt = float(dt_s)
    except ValueError:
        raise SystemExit(f"{field} {spec!r}: the timestep must be a number of seconds (got {dt_s!r})") from None
    if not (math.isfinite(dt) and 0 < dt <= 0.01):
        raise SystemExit(f"{field} {spec!r}: the timestep must be in (0, 0.01] s (got {dt_s})")
    try:
        sub = int(sub_s)
    except ValueError:
        raise SystemExit(f"{field} {spec!r}: substeps must be an integer in [1, 64] (got {sub_s!r})") from None
    if not 1 <= sub <= 64:
        raise SystemExit(f"{field} {spec!r}: substeps must be an integer in [1, 64] (got {sub})")
    if abs(dt * sub - tick) > 1e-9 * tick:
        fit = round(tick / dt)  # the substeps that would make this timestep's tick, if there are any
        hint = f"{integ}:{dt_s}:{fit}" if 1 <= fit <= 64 and abs(dt * fit - tick) <= 1e-9 * tick \
            else f"{integ}:{tick / sub:g}:{sub}"
        raise SystemExit(f"{field} {spec!r}: timestep x substeps must be the {tick * 1e3:g} ms control tick "
                         f"(got {dt * sub * 1e3:g} ms; e.g. {hint})")
    return Cell(integ, dt, sub)


def cell_configs(physics: str, cell: Cell):
    """(ModelConfig, TaskConfig) of the physics version with the cell's integrator and steps."""
    return physics_configs(physics, model={"physics": {"timestep": cell.timestep, "substeps": cell.substeps,
                                                       "integrator": cell.integrator}})


def tick_trajectory(physics: str, cell: Cell, theta: np.ndarray, duration: float) -> dict[str, Any]:
    """The noise-free rollout of theta in `cell`: the state at the end of every control tick
    (tick times, arm joint angles [n, 4], ball centres [n, 6]), its outcome and its wall time."""
    mc, tc = cell_configs(physics, cell)
    sim = Simulator(mc, tc, num_threads=1)
    try:
        t0 = time.perf_counter()
        r = sim.rollout(theta[None], seeds=None, duration=duration, record=True, early_stop=False)
        wall = time.perf_counter() - t0
        layout = sim.ix.state
    finally:
        sim.close()
    ticks = r.state[0][cell.substeps - 1::cell.substeps]  # the state after each tick's last step
    return {"time": ticks[:, layout.time], "q": layout.arm_positions(ticks),
            "ball": layout.ball_positions(ticks).reshape(len(ticks), -1),
            "juggling_duration": float(r.duration[0]), "catches": int(r.catches[0]),
            "physics_steps": int(r.simulated_steps[0]), "wall_seconds": wall}


def differences(a: dict, b: dict, windows: list[float], tick: float) -> dict[str, dict[str, float]]:
    """Max |arm joint angle difference| (rad) and max |ball position difference| (m) of two tick
    trajectories over each window t <= w."""
    n = min(len(a["q"]), len(b["q"]))
    if n and np.max(np.abs(a["time"][:n] - b["time"][:n])) > 1e-9:
        raise RuntimeError("the two cells' control ticks are not at the same times")
    dq = np.abs(a["q"][:n] - b["q"][:n]).max(axis=1)
    db = np.abs(a["ball"][:n] - b["ball"][:n]).max(axis=1)
    out: dict[str, dict[str, float]] = {"arm_rad": {}, "ball_m": {}}
    for w in windows:
        m = min(n, int(math.floor(w / tick + 1e-9)))  # ticks ending at t <= w
        out["arm_rad"][f"{w:g}"] = float(dq[:m].max()) if m else 0.0
        out["ball_m"][f"{w:g}"] = float(db[:m].max()) if m else 0.0
    return out


def order(e1: float, e2: float, ratio: float) -> float | None:
    """The observed order of convergence log(e1 / e2) / log(ratio); None where it is undefined."""
    if not (e1 > 0 and e2 > 0 and ratio > 1):
        return None
    return math.log(e1 / e2) / math.log(ratio)


def orders(coarse: dict, fine: dict, ratio: float, windows: list[float]) -> dict[str, dict[str, float | None]]:
    """Per quantity and window, the order from the differences of a coarser step and of a finer
    one, `ratio` times smaller."""
    return {qty: {f"{w:g}": order(coarse[qty][f"{w:g}"], fine[qty][f"{w:g}"], ratio) for w in windows}
            for qty in ("arm_rad", "ball_m")}


def study(physics: str, theta: np.ndarray, cells: list[Cell], reference: Cell, duration: float,
          windows: list[float], tick: float) -> dict[str, Any]:
    """Every cell's tick trajectory, its differences to the reference, the successive pairs of
    each integrator and the observed orders (see HELP)."""
    traj = {}
    for c in cells:
        traj[c] = tick_trajectory(physics, c, theta, duration)
        print(f"{c.label:26s} juggled {traj[c]['juggling_duration']:6.3f} s, {traj[c]['catches']} catches  "
              f"({traj[c]['wall_seconds']:.1f} s wall)", flush=True)
    rows = {}
    for c in cells:
        t = traj[c]
        rows[c] = {"key": c.key, "integrator": c.integrator, "timestep": c.timestep, "substeps": c.substeps,
                   "juggling_duration": t["juggling_duration"], "catches": t["catches"],
                   "physics_steps": t["physics_steps"], "wall_seconds": t["wall_seconds"],
                   "vs_reference": differences(t, traj[reference], windows, tick)}
    pairs, ords = [], []
    for integ in dict.fromkeys(c.integrator for c in cells):
        steps = sorted((c for c in cells if c.integrator == integ), key=lambda c: -c.timestep)
        chain = [{"integrator": integ, "coarse": a.key, "fine": b.key, "step_ratio": a.timestep / b.timestep,
                  **differences(traj[a], traj[b], windows, tick)} for a, b in zip(steps[:-1], steps[1:])]
        pairs += chain
        # three successive steps with one ratio: the order from their two pair differences
        for p1, p2 in zip(chain[:-1], chain[1:]):
            if abs(p1["step_ratio"] - p2["step_ratio"]) <= 1e-9 * p1["step_ratio"]:
                ords.append({"integrator": integ, "from": "pairs", "cells": [p1["coarse"], p1["fine"], p2["fine"]],
                             "step_ratio": p1["step_ratio"], **orders(p1, p2, p1["step_ratio"], windows)})
        # two successive steps other than the reference: the order from their differences to it
        others = [c for c in steps if c != reference]
        for a, b in zip(others[:-1], others[1:]):
            ratio = a.timestep / b.timestep
            ords.append({"integrator": integ, "from": "reference", "cells": [a.key, b.key], "step_ratio": ratio,
                         **orders(rows[a]["vs_reference"], rows[b]["vs_reference"], ratio, windows)})
    return {"cells": list(rows.values()), "pairs": pairs, "orders": ords}


def print_table(result: dict) -> None:
    ws = result["windows"]
    head = "  ".join(f"t<={w:g}" for w in ws)
    print(f"\nagainst the reference {result['reference']}: max |d q| (rad) | max |d ball| (m)   [{head}]")
    for r in result["cells"]:
        dq = " ".join(f"{r['vs_reference']['arm_rad'][f'{w:g}']:.1e}" for w in ws)
        db = " ".join(f"{r['vs_reference']['ball_m'][f'{w:g}']:.1e}" for w in ws)
        print(f"  {r['key']:22s} {dq} | {db}   juggled {r['juggling_duration']:.3f} s  {r['wall_seconds']:.1f} s")
    print("successive steps:")
    for p in result["pairs"]:
        dq = " ".join(f"{p['arm_rad'][f'{w:g}']:.1e}" for w in ws)
        db = " ".join(f"{p['ball_m'][f'{w:g}']:.1e}" for w in ws)
        print(f"  {p['coarse']:>20s} - {p['fine']:20s} {dq} | {db}")
    print("observed orders (arm | ball):")
    for o in result["orders"]:
        def fmt(qty):
            return " ".join("-" if o[qty][f"{w:g}"] is None else f"{o[qty][f'{w:g}']:.2f}" for w in ws)
        print(f"  {o['from']:9s} {' > '.join(o['cells']):60s} {fmt('arm_rad')} | {fmt('ball_m')}")


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HELP)
    p.add_argument("--policy", default="hand_tuned@v2",
                   help="a named policy (expert_init, hand_tuned, hand_tuned@v2) or a params file (a vector, a run's "
                        "JSON, a checkpoint), as benchmark.analysis.convergence resolves them")
    p.add_argument("--physics", default=DEFAULT_PHYSICS, help=f"the physics version ({' | '.join(PHYSICS_VERSIONS)})")
    p.add_argument("--duration", type=float, default=2.0, help=f"s per rollout, in (0, {MAX_DURATION:g}]")
    p.add_argument("--cells", nargs="+", default=None,
                   help="integrator:timestep:substeps per cell (timestep in s; timestep x substeps = 2 ms; "
                        f"e.g. RK4:0.002:1); default {' '.join(DEFAULT_CELLS)}")
    p.add_argument("--reference", default=None,
                   help=f"the cell every other is compared with, added to the cells if not one of them (default "
                        f"{DEFAULT_REFERENCE} with the default cells, else the finest timestep of --cells)")
    p.add_argument("--windows", nargs="+", type=float, default=None,
                   help="s: differences over t <= each (default 0.05 0.5 1 2, those within --duration)")
    p.add_argument("--out", type=Path, default=Path("results/physics_v2/step_trajectory.json"))
    args = p.parse_args(argv)
    if args.physics not in PHYSICS_VERSIONS:
        raise SystemExit(f"--physics must be one of {list(PHYSICS_VERSIONS)} (got {args.physics!r})")
    tick = physics_configs(args.physics)[0].physics.control_timestep
    if not (math.isfinite(args.duration) and tick <= args.duration <= MAX_DURATION):
        raise SystemExit(f"--duration must be in [{tick:g}, {MAX_DURATION:g}] s (got {args.duration:g})")
    cells = [parse_cell(s, "--cells", tick) for s in (DEFAULT_CELLS if args.cells is None else args.cells)]
    if len(set(cells)) != len(cells):
        dup = next(c for c in cells if cells.count(c) > 1)
        raise SystemExit(f"--cells: {dup.key} is given twice")
    given = list(cells)  # a model error names --cells for these, --reference for the reference alone
    if args.reference is not None or args.cells is None:
        reference = parse_cell(DEFAULT_REFERENCE if args.reference is None else args.reference, "--reference", tick)
        if reference not in cells:
            cells.append(reference)
    else:
        reference = min(cells, key=lambda c: c.timestep)
    if args.windows is None:
        windows = [w for w in DEFAULT_WINDOWS if w < args.duration - 1e-9]
    else:
        bad = [w for w in args.windows if not (math.isfinite(w) and tick <= w <= args.duration)]
        if bad:
            raise SystemExit(f"--windows must each be in [{tick:g}, --duration = {args.duration:g}] s (got {bad[0]:g})")
        windows = sorted(set(w for w in args.windows if w < args.duration - 1e-9))
    windows.append(args.duration)  # the whole rollout is always one window
    for c in cells:  # every model is checked (envs.config) before any simulation
        try:
            cell_configs(args.physics, c)
        except ValueError as exc:
            option = "--cells" if c in given else "--reference"
            raise SystemExit(f"{option} {c.integrator}:{c.timestep:g}:{c.substeps}: {exc}") from None
    check_writable(args.out, field="--out", suffixes=(".json",))
    theta = resolve_policy(args.policy, args.physics)  # ConfigError: one line
    result = {"what": "a policy's noise-free rollout against the physics step and integrator: arm and ball "
                      "differences at the 2 ms control ticks (benchmark.analysis.step_trajectory)",
              "command": "python -m benchmark.analysis.step_trajectory " + " ".join(argv),
              "physics": args.physics, "policy": args.policy, "theta": theta.tolist(), "duration": args.duration,
              "control_tick": tick, "windows": windows, "reference": reference.key, "noise": "none",
              "num_threads": 1}
    result.update(study(args.physics, theta, cells, reference, args.duration, windows, tick))
    result["machine"] = machine()
    print_table(result)
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
