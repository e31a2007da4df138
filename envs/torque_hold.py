"""The WAM's 500 Hz torque loop as a MuJoCo actuator plugin: torque computed at each control
tick from the state at the tick's start and held over the tick's physics steps, inside C.

The WAM computes its joint torque from the measured state once per 2 ms control tick and holds
it ([thesis] 5.1: "500Hz torque control"). MuJoCo's native features do not express that:
actuator `delay`/`nsample`/`interp` delay the *control* (not the measured state), a sensor's
`interval` holds a sensor reading but no actuator reads sensors, and a Python `mjcb_control`
would run Python in every physics step. An actuator plugin does it exactly at C speed: its
`compute` runs inside every `mj_step` (so `mujoco.rollout`, its threads and the chunking of
envs.physics_loop work unchanged), and its state (the tick it computed and the torque it holds)
is part of mjSTATE_FULLPHYSICS, so a rollout split into chunks, or continued on another thread's
MjData, is bit-identical to one stepped without a break.

The C source is compiled once per MuJoCo version and source text into a cache directory
(JUGGLING_BENCH_CACHE, default ~/.cache/juggling_bench) with the system C compiler (CC, default
cc) and loaded into MuJoCo's plugin registry on first use.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import mujoco

PLUGIN_NAME = "juggling.torque_hold"
#: per instance: [physics steps taken since reset, the tick whose torque is held (-1: none yet),
#: the held torque (N m)]
NSTATE = 3

# One plugin instance per arm joint, on the actuator `p<j>` (ctrl = q_ref of the joint). The
# plugin counts the physics steps taken since the reset in its state (`advance` runs once at the
# end of every mj_step, whatever the integrator); step k belongs to tick k // substeps. At the
# first evaluation of a tick it computes
#
#     tau = clip(kp (q_ref - q) + kd (qd_ref - qd) + g(q), actuatorfrcrange)
#
# from the state of that evaluation and stores (tick, tau); every later evaluation of the tick
# outputs the stored tau. The first evaluation of a tick is at the start of its first step for
# every integrator: Euler and the implicit ones evaluate once per step, at its start; RK4 evaluates
# four times per step (at t, t + h/2, t + h/2, t + h), all with the step's count, so its stages,
# including the last one at the next tick's time, see the torque computed at the tick's start.
# kp is the plugin actuator's gainprm[0]; kd and qd_ref are the gainprm[0] and the ctrl of the other
# actuator on the same joint (`v<j>`, a velocity actuator with zero gear: it carries the reference
# and the gain but applies no force). Both gains are read from the model at each tick, so
# envs.model_noise's per-rollout gains apply as they do to the PD-in-step model. g(q) is the
# gravity compensation of MuJoCo's `gravcomp` (the weight of the joint's subtree at its centre of
# mass, projected on the joint axis), computed from the tick's configuration (config `gravcomp` =
# 1) or left out (0). The count is part of mjSTATE_FULLPHYSICS, so a state set with mj_setState
# continues its ticks; a state built from mj_resetData starts at tick 0.
_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <mujoco/mujoco.h>

typedef struct { int substeps; int gravcomp; } HoldConfig;

static int hold_nstate(const mjModel* m, int instance) { return 3; }

static int config_int(const mjModel* m, int instance, const char* key, int fallback) {
  const char* s = mj_getPluginConfig(m, instance, key);
  return (s && s[0]) ? atoi(s) : fallback;
}

static int hold_init(const mjModel* m, mjData* d, int instance) {
  HoldConfig* c = (HoldConfig*) malloc(sizeof(HoldConfig));
  if (!c) return -1;
  c->substeps = config_int(m, instance, "substeps", 1);
  c->gravcomp = config_int(m, instance, "gravcomp", 1);
  if (c->substeps < 1) { free(c); return -1; }
  d->plugin_data[instance] = (uintptr_t) c;
  return 0;
}

static void hold_destroy(mjData* d, int instance) {
  free((void*) d->plugin_data[instance]);
  d->plugin_data[instance] = 0;
}

static void hold_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  HoldConfig* c = (HoldConfig*) malloc(sizeof(HoldConfig));
  *c = *(const HoldConfig*) src->plugin_data[instance];
  dest->plugin_data[instance] = (uintptr_t) c;
}

static void hold_reset(const mjModel* m, mjtNum* state, void* data, int instance) {
  state[0] = 0;   /* no step taken yet */
  state[1] = -1;  /* no tick computed yet: the first evaluation computes */
  state[2] = 0;
}

static void hold_compute(const mjModel* m, mjData* d, int instance, int capability) {
  int act = -1;
  for (int i = 0; i < m->nu; i++) {
    if (m->actuator_plugin[i] == instance) { act = i; break; }
  }
  if (act < 0) return;
  mjtNum* st = d->plugin_state + m->plugin_stateadr[instance];
  const HoldConfig* c = (const HoldConfig*) d->plugin_data[instance];
  long long tick = (long long) st[0] / c->substeps;
  if (st[1] != (mjtNum) tick) {
    int jnt = m->actuator_trnid[2 * act];
    int qadr = m->jnt_qposadr[jnt], vadr = m->jnt_dofadr[jnt];
    mjtNum kp = m->actuator_gainprm[act * mjNGAIN];
    mjtNum kd = 0, qd_ref = 0;
    for (int i = 0; i < m->nu; i++) {
      if (i != act && m->actuator_plugin[i] < 0 && m->actuator_trntype[i] == mjTRN_JOINT &&
          m->actuator_trnid[2 * i] == jnt) {
        kd = m->actuator_gainprm[i * mjNGAIN];
        qd_ref = d->ctrl[i];
        break;
      }
    }
    mjtNum tau = kp * (d->ctrl[act] - d->qpos[qadr]) + kd * (qd_ref - d->qvel[vadr]);
    if (c->gravcomp) {
      /* -axis . ((com - anchor) x (M gravity)): what MuJoCo's gravcomp applies to this joint */
      int body = m->jnt_bodyid[jnt];
      mjtNum mass = m->body_subtreemass[body];
      const mjtNum* com = d->subtree_com + 3 * body;
      const mjtNum* anchor = d->xanchor + 3 * jnt;
      const mjtNum* axis = d->xaxis + 3 * jnt;
      mjtNum r[3] = {com[0] - anchor[0], com[1] - anchor[1], com[2] - anchor[2]};
      mjtNum f[3] = {mass * m->opt.gravity[0], mass * m->opt.gravity[1], mass * m->opt.gravity[2]};
      mjtNum t[3] = {r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]};
      tau -= axis[0] * t[0] + axis[1] * t[1] + axis[2] * t[2];
    }
    if (m->jnt_actfrclimited[jnt]) {
      mjtNum lo = m->jnt_actfrcrange[2 * jnt], hi = m->jnt_actfrcrange[2 * jnt + 1];
      tau = tau < lo ? lo : (tau > hi ? hi : tau);
    }
    st[1] = (mjtNum) tick;
    st[2] = tau;
  }
  d->actuator_force[act] = st[2];
}

static void hold_advance(const mjModel* m, mjData* d, int instance) {
  d->plugin_state[m->plugin_stateadr[instance]] += 1;  /* one physics step taken */
}

static const char* hold_attributes[] = {"substeps", "gravcomp"};

mjPLUGIN_LIB_INIT(juggling_torque_hold) {
  mjpPlugin p;
  mjp_defaultPlugin(&p);
  p.name = "juggling.torque_hold";
  p.capabilityflags |= mjPLUGIN_ACTUATOR;
  p.nattribute = 2;
  p.attributes = hold_attributes;
  p.nstate = hold_nstate;
  p.init = hold_init;
  p.destroy = hold_destroy;
  p.copy = hold_copy;
  p.reset = hold_reset;
  p.compute = hold_compute;
  p.advance = hold_advance;
  mjp_registerPlugin(&p);
}
"""

_lock = threading.Lock()
_handle: ctypes.CDLL | None = None


def _cache_dir() -> Path:
    return Path(os.environ.get("JUGGLING_BENCH_CACHE", Path.home() / ".cache" / "juggling_bench"))


def compile_library(source: str, name: str) -> Path:
    """A shared library built from C `source` against MuJoCo's headers and library, cached by
    the source text and the MuJoCo version (also for the benchmarks' own C callbacks)."""
    key = hashlib.sha256((source + mujoco.__version__).encode()).hexdigest()[:16]
    out = _cache_dir() / f"{name}_{mujoco.__version__}_{key}.so"
    if not out.exists():
        _compile(out, source)
    return out


def _compile(out: Path, source: str = _SOURCE) -> None:
    mj_dir = Path(mujoco.__file__).parent
    lib = next(mj_dir.glob("libmujoco.so*"), None)
    if lib is None:
        raise RuntimeError(f"the torque-hold plugin needs MuJoCo's shared library; none in {mj_dir}")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        src = Path(tmp) / (out.stem + ".c")
        src.write_text(source)
        so = Path(tmp) / out.name
        cc = os.environ.get("CC", "cc")
        cmd = [cc, "-O2", "-fPIC", "-shared", "-std=c99", f"-I{mj_dir / 'include'}", str(src), "-o", str(so),
               f"-L{mj_dir}", f"-l:{lib.name}", f"-Wl,-rpath,{mj_dir}", "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except FileNotFoundError:
            raise RuntimeError(f"controller.loop=torque_hold compiles a MuJoCo plugin with a C compiler; "
                               f"'{cc}' was not found (set CC)") from None
        if proc.returncode != 0:
            raise RuntimeError(f"compiling {out.stem} failed ({' '.join(cmd)}):\n{proc.stderr}")
        os.replace(so, out)  # atomic: concurrent processes see the whole library or none


def ensure_loaded() -> None:
    """Compile (once per cache) and register the plugin in this process (once)."""
    global _handle
    with _lock:
        if _handle is not None:
            return
        _handle = ctypes.CDLL(str(compile_library(_SOURCE, "torque_hold")))  # its constructor registers the plugin
