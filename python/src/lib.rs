//! The Rust core of the `ppo_iox` Python package: one environment ([`Core`]) or many stepped in
//! Rust threads with the GIL released ([`VecCore`]), over the same [`actor::task::Env`] the
//! actors step. The Gymnasium classes around them are Python's (python/ppo_iox): a PyO3 class
//! cannot subclass `gymnasium.Env`, which trainers check for.

use std::path::PathBuf;
use std::sync::Arc;

use actor::task::{Env, EnvOptions, Origin, ParamValue, TaskParams, TaskSpec};
use numpy::{
    PyArray1, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2,
};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

/// A task by a built-in's name (`Hopper`, `Hopper-v5`), a task file's path (`….toml`), or a
/// task file's text (relative paths in it are taken from the current directory).
fn spec_of(task: &str) -> PyResult<Arc<TaskSpec>> {
    let spec = if actor::task::is_task_file(task) {
        actor::task::find_task(task)
    } else if task.contains('\n') || task.contains('=') {
        let here = std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."));
        TaskSpec::parse(task, Origin::File(here.join("<task text>"))).map(Arc::new)
    } else {
        actor::task::find_task(task)
    };
    spec.map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Keyword arguments as task parameters: a bool, a number, a pair of numbers (a range) or a
/// string (a model file), under the task's parameter names (Gymnasium's for the built-ins).
fn params_of(params: Option<&Bound<'_, PyDict>>) -> PyResult<TaskParams> {
    let mut out = TaskParams::default();
    let Some(params) = params else {
        return Ok(out);
    };
    for (key, value) in params.iter() {
        let name: String = key.extract()?;
        let value = if let Ok(b) = value.cast::<pyo3::types::PyBool>() {
            ParamValue::Bool(b.is_true())
        } else if let Ok(x) = value.extract::<f64>() {
            ParamValue::Number(x)
        } else if let Ok(text) = value.extract::<String>() {
            ParamValue::Text(text)
        } else if let Ok((lo, hi)) = value.extract::<(f64, f64)>() {
            ParamValue::Range(lo, hi)
        } else if let Ok([lo, hi]) = value.extract::<[f64; 2]>() {
            ParamValue::Range(lo, hi)
        } else {
            return Err(PyTypeError::new_err(format!(
                "{name}: a task parameter is a bool, a number, a (low, high) pair or a string, not {}",
                value.get_type().name()?
            )));
        };
        out.set(&name, value);
    }
    Ok(out)
}

fn env_error(e: actor::task::EnvError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Builds environment `k` of a task: the reset RNG seeded `seed`.
fn make_env(
    spec: &Arc<TaskSpec>,
    params: &TaskParams,
    assets: Option<&PathBuf>,
    seed: u64,
    max_episode_steps: Option<usize>,
) -> PyResult<Env> {
    let options = EnvOptions {
        assets: assets.cloned(),
        seed,
        zero_reset_noise: false,
        max_episode_len: max_episode_steps,
        params: params.clone(),
    };
    Env::new(Arc::clone(spec), &options).map_err(env_error)
}

/// What both classes tell Python about their task.
fn describe<'py>(py: Python<'py>, env: &Env) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let spec = env.spec();
    let (low, high) = env.action_bounds();
    let (qpos0, nv) = env.state_sizes();
    d.set_item("name", spec.gym_id())?;
    d.set_item("obs_dim", env.obs_dim())?;
    d.set_item("act_dim", env.act_dim())?;
    d.set_item("action_low", low.to_vec())?;
    d.set_item("action_high", high.to_vec())?;
    d.set_item("dt", env.dt())?;
    d.set_item("frame_skip", env.frame_skip())?;
    d.set_item("max_episode_steps", env.max_episode_len())?;
    let terms: Vec<&str> = env.reward_info().iter().map(|(n, _)| n.as_str()).collect();
    d.set_item("reward_terms", PyList::new(py, terms)?)?;
    d.set_item("obs_parts", env.obs_parts())?;
    d.set_item("qpos0", qpos0.to_vec())?;
    d.set_item("nv", nv)?;
    d.set_item("task_text", spec.text.clone())?;
    Ok(d)
}

/// One environment of a task.
#[pyclass(module = "ppo_iox._core")]
struct Core {
    env: Env,
}

#[pymethods]
impl Core {
    #[new]
    #[pyo3(signature = (task, params=None, assets=None, seed=0, max_episode_steps=None))]
    fn new(
        task: &str,
        params: Option<&Bound<'_, PyDict>>,
        assets: Option<PathBuf>,
        seed: u64,
        max_episode_steps: Option<usize>,
    ) -> PyResult<Core> {
        let spec = spec_of(task)?;
        let params = params_of(params)?;
        let env = make_env(&spec, &params, assets.as_ref(), seed, max_episode_steps)?;
        Ok(Core { env })
    }

    /// The task's sizes, bounds, timing, reward terms and initial state.
    fn describe<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        describe(py, &self.env)
    }

    /// A new episode (from the reset RNG restarted at `seed`, when given; in the state
    /// (`qpos`, `qvel`) instead of the task's reset, when given); its observation.
    #[pyo3(signature = (seed=None, qpos=None, qvel=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        qpos: Option<Vec<f64>>,
        qvel: Option<Vec<f64>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        if let Some(seed) = seed {
            self.env.reseed(seed);
        }
        let obs = match (qpos, qvel) {
            (None, None) => self.env.reset(),
            (Some(qpos), Some(qvel)) => self.env.reset_to(&qpos, &qvel).map_err(env_error)?,
            _ => return Err(PyValueError::new_err("a state is qpos and qvel, both")),
        };
        Ok(PyArray1::from_slice(py, obs))
    }

    /// One step: (observation, reward, terminated, truncated, the reward terms by name).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let action = action.as_slice()?;
        let step = self.env.step(action).map_err(env_error)?;
        let terms = PyDict::new(py);
        for (name, value) in self.env.reward_info() {
            terms.set_item(name, value)?;
        }
        let obs = PyArray1::from_slice(py, self.env.obs());
        (obs, step.reward, step.terminated, step.truncated, terms).into_pyobject(py)
    }

    /// Puts the simulation in (qpos, qvel), as a reset leaves it; the observation there.
    fn set_state<'py>(
        &mut self,
        py: Python<'py>,
        qpos: Vec<f64>,
        qvel: Vec<f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let obs = self.env.set_state(&qpos, &qvel).map_err(env_error)?;
        Ok(PyArray1::from_slice(py, obs))
    }
}

/// MuJoCo's offscreen renderer of one [`Core`], with the task's Gymnasium camera (made on the
/// first frame, as Gymnasium frames its camera on the first frame's geoms). Its OpenGL context
/// belongs to the thread that made it, so it is used from that thread only.
#[pyclass(module = "ppo_iox._core", unsendable)]
struct Renderer {
    renderer: Option<actor::task::render::MjRenderer>,
    width: u32,
    height: u32,
}

#[pymethods]
impl Renderer {
    #[new]
    #[pyo3(signature = (width=480, height=480))]
    fn new(width: u32, height: u32) -> PyResult<Renderer> {
        if width == 0 || height == 0 {
            return Err(PyValueError::new_err("a frame is at least 1 × 1 pixels"));
        }
        Ok(Renderer {
            renderer: None,
            width,
            height,
        })
    }

    /// `core`'s current state as an RGB image, (height, width, 3) uint8.
    fn render<'py>(
        &mut self,
        py: Python<'py>,
        mut core: PyRefMut<'_, Core>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let env = &mut core.env;
        let renderer = match &mut self.renderer {
            Some(r) => r,
            None => {
                let r = actor::task::render::renderer(env, self.width, self.height).map_err(|e| {
                    PyRuntimeError::new_err(format!(
                        "{e}: rendering needs EGL and Mesa (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
                    ))
                })?;
                self.renderer.insert(r)
            }
        };
        let rgb = actor::task::render::frame(renderer, env).map_err(PyRuntimeError::new_err)?;
        let (h, w) = (self.height as usize, self.width as usize);
        PyArray1::from_slice(py, rgb)
            .reshape([h, w, 3])
            .map_err(|e| PyRuntimeError::new_err(format!("a frame of {w} × {h}: {e}")))
    }
}

/// Many environments of one task, stepped in Rust threads with the GIL released, into arrays
/// Python made once. Gymnasium's next-step autoreset: an environment that ended is reset at the
/// next `step` (its action unused), which returns its first observation, reward 0 and no flags.
#[pyclass(module = "ppo_iox._core")]
struct VecCore {
    envs: Vec<Env>,
    /// Ended at the last step: reset at the next.
    ended: Vec<bool>,
    /// The stepping threads, when more than one.
    pool: Option<rayon::ThreadPool>,
}

/// One environment's share of a vector step: its rows of every output.
struct Row<'a> {
    env: &'a mut Env,
    ended: &'a mut bool,
    action: &'a [f64],
    obs: &'a mut [f64],
    reward: &'a mut f64,
    terminated: &'a mut bool,
    truncated: &'a mut bool,
    terms: &'a mut [f64],
}

impl Row<'_> {
    fn step(self) -> Result<(), actor::task::EnvError> {
        let (reward, terminated, truncated) = if std::mem::take(self.ended) {
            self.env.reset();
            self.terms.fill(0.0);
            (0.0, false, false)
        } else {
            let s = self.env.step(self.action)?;
            for (t, (_, v)) in self.terms.iter_mut().zip(self.env.reward_info()) {
                *t = *v;
            }
            *self.ended = s.terminated || s.truncated;
            (s.reward, s.terminated, s.truncated)
        };
        self.obs.copy_from_slice(self.env.obs());
        (*self.reward, *self.terminated, *self.truncated) = (reward, terminated, truncated);
        Ok(())
    }
}

/// Runs `rows` on `pool` (inline when it has one thread or there is one row); the first error,
/// if any.
fn run_rows(
    rows: Vec<Row<'_>>,
    pool: Option<&rayon::ThreadPool>,
) -> Result<(), actor::task::EnvError> {
    use rayon::prelude::*;
    match pool {
        Some(pool) if rows.len() > 1 => {
            pool.install(|| rows.into_par_iter().try_for_each(Row::step))
        }
        _ => rows.into_iter().try_for_each(Row::step),
    }
}

#[pymethods]
impl VecCore {
    #[new]
    #[pyo3(signature = (task, num_envs, params=None, assets=None, seed=0, max_episode_steps=None, threads=None))]
    fn new(
        task: &str,
        num_envs: usize,
        params: Option<&Bound<'_, PyDict>>,
        assets: Option<PathBuf>,
        seed: u64,
        max_episode_steps: Option<usize>,
        threads: Option<usize>,
    ) -> PyResult<VecCore> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let spec = spec_of(task)?;
        let params = params_of(params)?;
        let envs = (0..num_envs as u64)
            .map(|k| make_env(&spec, &params, assets.as_ref(), seed + k, max_episode_steps))
            .collect::<PyResult<Vec<Env>>>()?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = threads.unwrap_or(cores).clamp(1, num_envs);
        let pool = (threads > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|k| format!("ppo_iox-{k}"))
                    .build()
            })
            .transpose()
            .map_err(|e| PyValueError::new_err(format!("starting {threads} threads: {e}")))?;
        Ok(VecCore {
            ended: vec![false; num_envs],
            envs,
            pool,
        })
    }

    fn describe<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        describe(py, &self.envs[0])
    }

    /// Resets every environment (environment k's RNG restarted at `seed + k` when `seed` is
    /// given) into `obs` (num_envs × obs_dim).
    #[pyo3(signature = (obs, seed=None))]
    fn reset(&mut self, mut obs: PyReadwriteArray2<'_, f64>, seed: Option<u64>) -> PyResult<()> {
        let dim = self.envs[0].obs_dim();
        let obs = obs.as_slice_mut()?;
        check_len("obs", obs.len(), self.envs.len() * dim)?;
        for (k, (env, row)) in self.envs.iter_mut().zip(obs.chunks_mut(dim)).enumerate() {
            if let Some(seed) = seed {
                env.reseed(seed + k as u64);
            }
            row.copy_from_slice(env.reset());
        }
        self.ended.fill(false);
        Ok(())
    }

    /// Resets now every environment that ended at the last step, writing its first observation
    /// into its row of `obs` (num_envs × obs_dim): same-step autoreset, as Stable-Baselines3's
    /// vector envs have it, on top of [`VecCore::step`]. The indices reset.
    fn reset_ended(&mut self, mut obs: PyReadwriteArray2<'_, f64>) -> PyResult<Vec<usize>> {
        let dim = self.envs[0].obs_dim();
        let obs = obs.as_slice_mut()?;
        check_len("obs", obs.len(), self.envs.len() * dim)?;
        let mut reset = Vec::new();
        for (k, ((env, ended), row)) in (self.envs.iter_mut().zip(self.ended.iter_mut()))
            .zip(obs.chunks_mut(dim))
            .enumerate()
        {
            if std::mem::take(ended) {
                row.copy_from_slice(env.reset());
                reset.push(k);
            }
        }
        Ok(reset)
    }

    /// One step of every environment, the GIL released: `actions` (num_envs × act_dim) in;
    /// observations, rewards, flags and reward terms (num_envs × terms) written in place.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArray2<'_, f64>,
        mut obs: PyReadwriteArray2<'_, f64>,
        mut rewards: PyReadwriteArray1<'_, f64>,
        mut terminated: PyReadwriteArray1<'_, bool>,
        mut truncated: PyReadwriteArray1<'_, bool>,
        mut terms: PyReadwriteArray2<'_, f64>,
    ) -> PyResult<()> {
        let n = self.envs.len();
        let (od, ad) = (self.envs[0].obs_dim(), self.envs[0].act_dim());
        let nt = self.envs[0].reward_info().len();
        let actions = actions.as_slice()?;
        let (obs, rewards) = (obs.as_slice_mut()?, rewards.as_slice_mut()?);
        let (terminated, truncated) = (terminated.as_slice_mut()?, truncated.as_slice_mut()?);
        let terms = terms.as_slice_mut()?;
        check_len("actions", actions.len(), n * ad)?;
        check_len("obs", obs.len(), n * od)?;
        check_len("rewards", rewards.len(), n)?;
        check_len("terminated", terminated.len(), n)?;
        check_len("truncated", truncated.len(), n)?;
        check_len("reward terms", terms.len(), n * nt)?;
        let pool = self.pool.as_ref();
        let rows: Vec<Row<'_>> = self
            .envs
            .iter_mut()
            .zip(self.ended.iter_mut())
            .zip(actions.chunks(ad.max(1)))
            .zip(obs.chunks_mut(od))
            .zip(rewards.iter_mut())
            .zip(terminated.iter_mut().zip(truncated.iter_mut()))
            .zip(terms.chunks_mut(nt.max(1)))
            .map(
                |((((((env, ended), action), obs), reward), (terminated, truncated)), terms)| Row {
                    env,
                    ended,
                    action,
                    obs,
                    reward,
                    terminated,
                    truncated,
                    terms: &mut terms[..nt],
                },
            )
            .collect();
        py.detach(|| run_rows(rows, pool)).map_err(env_error)
    }
}

fn check_len(what: &str, got: usize, want: usize) -> PyResult<()> {
    if got == want {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!(
            "{what} holds {got} numbers, not {want}"
        )))
    }
}

/// The built-in tasks' Gymnasium ids (`Hopper-v5`, …).
#[pyfunction]
fn builtins() -> Vec<String> {
    actor::task::builtin::all()
        .iter()
        .map(|t| t.gym_id())
        .collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Core>()?;
    m.add_class::<VecCore>()?;
    m.add_class::<Renderer>()?;
    m.add_function(wrap_pyfunction!(builtins, m)?)?;
    Ok(())
}
