// One policy step of MuJoCo C physics for a batch of envs, called by XLA as an FFI custom call.
//
// Why: the callback path (door_mjx/cpu_backend.py, jax.pure_callback into mujoco.rollout) pays on every
// policy step for Python: the callback's entry and exit, the world check in numpy, the state packing and
// the dtype conversions (docs/BENCHMARKS.md, "Where the CPU backend's time goes"). Here XLA hands the
// buffers to C directly; Python runs only when an env's world changed (a reset), to rewrite that env's
// MjModel (door_mjx.scene.apply_worlds_mujoco, the same code as the callback path).
//
// Numbers: each env's step is the one mujoco.rollout makes in the callback path, written out here in our
// own words: the full-physics state built from (qpos, qvel) at time 1 with zero act and a zero solver warm
// start, the user inputs cleared, the controls held for every substep, and a simulation that raised a
// warning held where it stopped. Which thread steps an env does not change its numbers.

#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <mujoco/mujoco.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

extern "C" {
// Python's world sync: rewrites the models of the envs whose world row changed and writes every env's
// model address into `models` (n entries); returns 0 on success.
typedef int (*DoorSyncFn)(const float* worlds, int64_t n, int64_t width, int64_t* models);
}

namespace {

constexpr double kStartTime = 1.0;  // a step starts here; below it MuJoCo reset the simulation

struct Physics {
  const mjModel* base;
  int nq, nv, nu, nstate, substeps, reward_substep, time_idx, threads;
  std::vector<int> qpos_idx, qvel_idx;
  DoorSyncFn sync;
  std::vector<float> worlds;  // the world rows the models hold now (n x width)
  std::vector<const mjModel*> models;
  std::vector<mjData*> datas;  // one per thread
  std::vector<double> state;   // per thread, one full-physics state vector
  std::mutex mu;               // one batch at a time per physics object
};

struct Batch {
  const float *qpos, *qvel, *ctrl;
  float *q_reward, *qpos_out, *qvel_out;
  bool* diverged;
};

bool Finite(const float* x, int k) {
  for (int i = 0; i < k; i++) {
    if (!std::isfinite(x[i])) return false;
  }
  return true;
}

void StepEnv(Physics& p, mjData* d, double* state, const Batch& b, int64_t e) {
  const mjModel* m = p.models[e];
  const float* qpos = b.qpos + e * p.nq;
  const float* qvel = b.qvel + e * p.nv;
  const float* ctrl = b.ctrl + e * p.nu;
  bool bad_input = !(Finite(qpos, p.nq) && Finite(qvel, p.nv));
  // user inputs that the controls do not set: as mujoco.rollout clears them
  mju_zero(d->qfrc_applied, m->nv);
  mju_zero(d->xfrc_applied, 6 * m->nbody);
  for (int i = 0; i < m->nbody; i++) {
    int id = m->body_mocapid[i];
    if (id >= 0) {
      mju_copy3(d->mocap_pos + 3 * id, m->body_pos + 3 * i);
      mju_copy4(d->mocap_quat + 4 * id, m->body_quat + 4 * i);
    }
  }
  for (int i = 0; i < m->neq; i++) d->eq_active[i] = m->eq_active0[i];
  std::memset(state, 0, sizeof(double) * p.nstate);
  state[p.time_idx] = kStartTime;
  for (int i = 0; i < p.nq; i++) state[p.qpos_idx[i]] = qpos[i];
  for (int i = 0; i < p.nv; i++) state[p.qvel_idx[i]] = qvel[i];
  mj_setState(m, d, state, mjSTATE_FULLPHYSICS);
  mju_zero(d->qacc_warmstart, m->nv);
  for (int i = 0; i < mjNWARNING; i++) d->warning[i].number = 0;
  bool held = false, restarted = false;
  for (int t = 0; t < p.substeps; t++) {
    if (!held) {
      for (int i = 0; i < mjNWARNING; i++) {
        if (d->warning[i].number) {
          held = true;
          break;
        }
      }
    }
    if (!held) {
      for (int i = 0; i < p.nu; i++) d->ctrl[i] = ctrl[i];
      mj_step(m, d);
    }
    if (d->time < kStartTime) restarted = true;
    if (t == p.reward_substep - 1) {
      for (int i = 0; i < p.nq; i++) b.q_reward[e * p.nq + i] = static_cast<float>(d->qpos[i]);
    }
  }
  for (int i = 0; i < p.nq; i++) b.qpos_out[e * p.nq + i] = static_cast<float>(d->qpos[i]);
  for (int i = 0; i < p.nv; i++) b.qvel_out[e * p.nv + i] = static_cast<float>(d->qvel[i]);
  b.diverged[e] = bad_input || restarted;
}

ffi::Error StepImpl(ffi::Buffer<ffi::F32> worlds, ffi::Buffer<ffi::F32> qpos, ffi::Buffer<ffi::F32> qvel,
                    ffi::Buffer<ffi::F32> ctrl, ffi::ResultBuffer<ffi::F32> q_reward,
                    ffi::ResultBuffer<ffi::F32> qpos_out, ffi::ResultBuffer<ffi::F32> qvel_out,
                    ffi::ResultBuffer<ffi::PRED> diverged, ffi::ThreadPool pool, int64_t handle) {
  Physics& p = *reinterpret_cast<Physics*>(handle);
  int64_t n = static_cast<int64_t>(qpos.element_count()) / p.nq;
  if (n < 1 || static_cast<int64_t>(qvel.element_count()) != n * p.nv ||
      static_cast<int64_t>(ctrl.element_count()) != n * p.nu ||
      static_cast<int64_t>(worlds.element_count()) % n != 0) {
    return ffi::Error::InvalidArgument("door_mjx step: the batch's qpos, qvel, ctrl and worlds disagree in size");
  }
  int64_t width = static_cast<int64_t>(worlds.element_count()) / n;
  std::lock_guard<std::mutex> lock(p.mu);
  const float* w = worlds.typed_data();
  if (p.worlds.size() != static_cast<size_t>(n * width) ||
      std::memcmp(p.worlds.data(), w, sizeof(float) * n * width) != 0) {
    // A world changed (a reset) or the batch is new: Python rewrites what changed and names every model.
    std::vector<int64_t> addrs(n, 0);
    if (p.sync(w, n, width, addrs.data()) != 0) {
      return ffi::Error::Internal("door_mjx step: the world sync raised (its message is on stderr)");
    }
    p.models.assign(n, nullptr);
    for (int64_t e = 0; e < n; e++) p.models[e] = reinterpret_cast<const mjModel*>(addrs[e]);
    p.worlds.assign(w, w + n * width);
  }
  Batch b{qpos.typed_data(), qvel.typed_data(), ctrl.typed_data(), q_reward->typed_data(),
          qpos_out->typed_data(), qvel_out->typed_data(), diverged->typed_data()};
  // Two jobs per thread, pulled in order from one counter: a job is a run of consecutive envs. The helpers
  // run on XLA's own thread pool (threads already running, where a new thread would wait for a core); the
  // caller takes jobs too, so the batch finishes even if no helper starts. A helper that starts after the
  // last job was taken touches only the shared counters it owns a reference to.
  int threads = static_cast<int>(std::min<int64_t>(p.threads, n));
  int64_t chunk = std::max<int64_t>(1, (n + 2 * threads - 1) / (2 * threads));
  int64_t jobs = (n + chunk - 1) / chunk;
  struct Counters {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto counters = std::make_shared<Counters>();
  Physics* pp = &p;
  const Batch* bp = &b;
  auto work = [pp, bp, n, chunk, jobs](Counters& c, int tid) {
    for (int64_t j = c.next++; j < jobs; j = c.next++) {
      for (int64_t e = j * chunk; e < std::min(n, (j + 1) * chunk); e++) {
        StepEnv(*pp, pp->datas[tid], pp->state.data() + tid * pp->nstate, *bp, e);
      }
      c.done++;
    }
  };
  for (int t = 1; t < threads; t++) {
    pool.Schedule([counters, work, t]() { work(*counters, t); });
  }
  work(*counters, 0);
  while (counters->done.load() < jobs) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

extern "C" {

// A physics object for the scene `base` (an mjModel* from MjModel._address, kept alive by the caller).
void* door_physics_new(int64_t base, int substeps, int reward_substep, int threads, const int* qpos_idx,
                       const int* qvel_idx, int time_idx, DoorSyncFn sync) {
  auto* p = new Physics();
  p->base = reinterpret_cast<const mjModel*>(base);
  p->nq = p->base->nq;
  p->nv = p->base->nv;
  p->nu = p->base->nu;
  p->nstate = mj_stateSize(p->base, mjSTATE_FULLPHYSICS);
  p->substeps = substeps;
  p->reward_substep = reward_substep;
  p->time_idx = time_idx;
  p->threads = threads < 1 ? 1 : threads;
  p->qpos_idx.assign(qpos_idx, qpos_idx + p->nq);
  p->qvel_idx.assign(qvel_idx, qvel_idx + p->nv);
  p->sync = sync;
  for (int t = 0; t < p->threads; t++) p->datas.push_back(mj_makeData(p->base));
  p->state.assign(static_cast<size_t>(p->threads) * p->nstate, 0.0);
  return p;
}

}  // extern "C"

XLA_FFI_DEFINE_HANDLER_SYMBOL(DoorMjxStep, StepImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<int64_t>("handle"));
