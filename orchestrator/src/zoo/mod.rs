//! `up --zoo FILE.yml`: an rl-baselines3-zoo PPO hyperparameter file (its `hyperparams/ppo.yml`
//! format) read for one task and mapped, key by key, onto ours as `--set` overrides that come
//! before the command line's own. Every key SB3's PPO would use is set (SB3's default when the
//! entry leaves it out), so none of our defaults leaks in; a key we cannot honour is an error
//! naming it, never dropped.
//!
//! The subset of YAML and Python its MuJoCo entries use: merge keys (`<<: *anchor`), `!!float`
//! tags, `lin_` schedules, and `policy_kwargs` / `normalize` as a Python expression string
//! (`dict(…)`, lists, numbers, True/False, `nn.ReLU`/`nn.Tanh`).

use std::path::Path;

use anyhow::{Context, bail};

pub mod python;

/// What the mapping resolved: the overrides (TOML `key=value`, in order), the actors (SB3's
/// n_envs) and one line per zoo key of what it became.
#[derive(Debug, Clone, PartialEq)]
pub struct ZooMapping {
    pub entry: String,
    pub sets: Vec<String>,
    pub actors: u32,
    pub table: Vec<(String, String, String)>,
}

/// The zoo entry of `task` in `file`: `T-v5`, `T-v4`, `T-v3`, `T-v2`, then `T` (our tasks are
/// Gymnasium's v5; older entries tune the same robots).
pub fn read(file: &Path, task: &str) -> anyhow::Result<ZooMapping> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    parse(&text, &file.display().to_string(), task)
}

/// [`read`] of a zoo file's `text`, named `file` in errors.
pub fn parse(text: &str, file: &str, task: &str) -> anyhow::Result<ZooMapping> {
    within_node_budget(text).with_context(|| format!("{file} is not YAML"))?;
    let mut doc: serde_yaml::Value =
        serde_yaml::from_str(text).with_context(|| format!("{file} is not YAML"))?;
    doc.apply_merge()
        .with_context(|| format!("{file}: merge keys"))?;
    let map = doc
        .as_mapping()
        .with_context(|| format!("{file} is not a mapping of entries"))?;
    let base = task.strip_suffix("-v5").unwrap_or(task);
    let names = ["-v5", "-v4", "-v3", "-v2", ""].map(|v| format!("{base}{v}"));
    let Some((entry, value)) = names
        .iter()
        .find_map(|n| map.get(n.as_str()).map(|v| (n.clone(), v)))
    else {
        let entries: Vec<&str> = map.keys().filter_map(|k| k.as_str()).collect();
        bail!(
            "{file} has no entry for {task} (looked for {}); its entries: {}",
            names.join(", "),
            entries.join(", ")
        );
    };
    let keys = value
        .as_mapping()
        .with_context(|| format!("{entry} is not a mapping of hyperparameters"))?;
    map_entry(&entry, keys).with_context(|| format!("{file}: entry {entry}"))
}

/// YAML's aliases repeat what they name, and aliases inside what they name repeat it again:
/// a file of a few hundred bytes can stand for millions of values (the "billion laughs"; the
/// YAML reader stops only at a hundred repetitions per event, after tens of megabytes). Before
/// the file is read into values, a pass that keeps nothing counts them, and more than a few per
/// byte of the file (rl-zoo's files hold well under one) is refused.
fn within_node_budget(text: &str) -> anyhow::Result<()> {
    use serde::de::{DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};
    struct Count<'a>(&'a std::cell::Cell<usize>);
    impl<'de> DeserializeSeed<'de> for Count<'_> {
        type Value = ();
        fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
            d.deserialize_any(self)
        }
    }
    impl Count<'_> {
        fn take<E: serde::de::Error>(&self) -> Result<(), E> {
            let left = self.0.get().checked_sub(1).ok_or_else(|| {
                E::custom("its aliases stand for more values than a file of its size holds")
            })?;
            self.0.set(left);
            Ok(())
        }
    }
    impl<'de> Visitor<'de> for Count<'_> {
        type Value = ();
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("YAML")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
            self.take()?;
            while seq.next_element_seed(Count(self.0))?.is_some() {}
            Ok(())
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
            self.take()?;
            while map.next_key_seed(Count(self.0))?.is_some() {
                map.next_value_seed(Count(self.0))?;
            }
            Ok(())
        }
        fn visit_bool<E: serde::de::Error>(self, _: bool) -> Result<(), E> {
            self.take()
        }
        fn visit_i64<E: serde::de::Error>(self, _: i64) -> Result<(), E> {
            self.take()
        }
        fn visit_u64<E: serde::de::Error>(self, _: u64) -> Result<(), E> {
            self.take()
        }
        fn visit_f64<E: serde::de::Error>(self, _: f64) -> Result<(), E> {
            self.take()
        }
        fn visit_str<E: serde::de::Error>(self, _: &str) -> Result<(), E> {
            self.take()
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<(), E> {
            self.take()
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<(), E> {
            self.take()
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
            d.deserialize_any(self)
        }
        fn visit_enum<A: serde::de::EnumAccess<'de>>(self, data: A) -> Result<(), A::Error> {
            // A tagged value (`!!float 1e6`, `!Custom x`): its tag, then its content.
            use serde::de::VariantAccess;
            self.take()?;
            let ((), variant) = data.variant_seed(Count(self.0))?;
            variant.newtype_variant_seed(Count(self.0))
        }
    }
    let budget = std::cell::Cell::new(4 * text.len() + 4096);
    for document in serde_yaml::Deserializer::from_str(text) {
        Count(&budget).deserialize(document)?;
    }
    Ok(())
}

/// SB3 2.x PPO's defaults for what an entry leaves out.
struct Sb3 {
    n_envs: u64,
    n_steps: u64,
    batch_size: u64,
    n_epochs: u64,
    gamma: f64,
    gae_lambda: f64,
    learning_rate: Schedule,
    clip_range: Schedule,
    ent_coef: f64,
    vf_coef: f64,
    max_grad_norm: f64,
    norm_obs: bool,
    norm_reward: bool,
    n_timesteps: Option<f64>,
    pi: Vec<u64>,
    vf: Vec<u64>,
    tanh: bool,
    log_std_init: f64,
    ortho_init: bool,
}

#[derive(Clone, Copy)]
enum Schedule {
    Constant(f64),
    /// `lin_x`: x at the start, linearly to 0 at the end.
    Linear(f64),
}

fn defaults() -> Sb3 {
    Sb3 {
        n_envs: 1,
        n_steps: 2048,
        batch_size: 64,
        n_epochs: 10,
        gamma: 0.99,
        gae_lambda: 0.95,
        learning_rate: Schedule::Constant(3e-4),
        clip_range: Schedule::Constant(0.2),
        ent_coef: 0.0,
        vf_coef: 0.5,
        max_grad_norm: 0.5,
        norm_obs: false,
        norm_reward: false,
        n_timesteps: None,
        pi: vec![64, 64],
        vf: vec![64, 64],
        tanh: true,
        log_std_init: 0.0,
        ortho_init: true,
    }
}

fn number(key: &str, v: &serde_yaml::Value) -> anyhow::Result<f64> {
    v.as_f64()
        .or_else(|| v.as_str().and_then(|s| s.trim().parse().ok()))
        .with_context(|| format!("{key}: {v:?} is not a number"))
}

fn count(key: &str, v: &serde_yaml::Value) -> anyhow::Result<u64> {
    let x = number(key, v)?;
    if x < 1.0 || x.fract() != 0.0 {
        bail!("{key}: {x} is not a positive whole number");
    }
    Ok(x as u64)
}

fn schedule(key: &str, v: &serde_yaml::Value) -> anyhow::Result<Schedule> {
    match v.as_str().and_then(|s| s.strip_prefix("lin_")) {
        Some(x) => x
            .parse()
            .map(Schedule::Linear)
            .map_err(|_| anyhow::anyhow!("{key}: {v:?} is not lin_<number>")),
        None => number(key, v).map(Schedule::Constant),
    }
}

/// Reads an entry's keys over SB3's defaults, refusing what we cannot honour.
fn read_entry(keys: &serde_yaml::Mapping) -> anyhow::Result<Sb3> {
    let mut s = defaults();
    for (k, v) in keys {
        let key = k.as_str().context("a key that is not a string")?;
        match key {
            "n_envs" => s.n_envs = count(key, v)?,
            "n_steps" => s.n_steps = count(key, v)?,
            "batch_size" => s.batch_size = count(key, v)?,
            "n_epochs" => s.n_epochs = count(key, v)?,
            "gamma" => s.gamma = number(key, v)?,
            "gae_lambda" => s.gae_lambda = number(key, v)?,
            "learning_rate" => s.learning_rate = schedule(key, v)?,
            "clip_range" => s.clip_range = schedule(key, v)?,
            "ent_coef" => s.ent_coef = number(key, v)?,
            "vf_coef" => s.vf_coef = number(key, v)?,
            "max_grad_norm" => s.max_grad_norm = number(key, v)?,
            "n_timesteps" => s.n_timesteps = Some(number(key, v)?),
            "policy" if v.as_str() == Some("MlpPolicy") => {}
            "policy" => bail!("policy: {v:?}; only MlpPolicy maps onto our networks"),
            "normalize" => normalize(&mut s, v)?,
            "policy_kwargs" => {
                let text = v.as_str().context("policy_kwargs is not a string")?;
                policy_kwargs(&mut s, &python::parse(text)?)?;
            }
            "clip_range_vf" => bail!(
                "clip_range_vf: SB3 clips the value prediction itself, where our clip_vloss \
                 takes the larger of the clipped and unclipped losses (CleanRL's); remove the key \
                 or translate it by hand"
            ),
            other => bail!(
                "{other}: a key this mapping does not know; the keys it maps are n_envs, \
                 n_steps, batch_size, n_epochs, gamma, gae_lambda, learning_rate, clip_range, \
                 ent_coef, vf_coef, max_grad_norm, normalize, n_timesteps, policy, policy_kwargs"
            ),
        }
    }
    Ok(s)
}

fn normalize(s: &mut Sb3, v: &serde_yaml::Value) -> anyhow::Result<()> {
    if let Some(on) = v.as_bool() {
        (s.norm_obs, s.norm_reward) = (on, on);
        return Ok(());
    }
    let text = v
        .as_str()
        .context("normalize is neither a bool nor a dict(...) string")?;
    let python::Value::Call(name, args) = python::parse(text)? else {
        bail!("normalize: {text:?} is not dict(...)");
    };
    if name != "dict" {
        bail!("normalize: {name}(...) is not dict(...)");
    }
    (s.norm_obs, s.norm_reward) = (true, true);
    for (k, v) in args {
        let on = v
            .as_bool()
            .with_context(|| format!("normalize: {k} is not True/False"))?;
        match k.as_str() {
            "norm_obs" => s.norm_obs = on,
            "norm_reward" => s.norm_reward = on,
            other => bail!("normalize: {other} is not one of norm_obs, norm_reward"),
        }
    }
    Ok(())
}

fn widths(key: &str, v: &python::Value) -> anyhow::Result<Vec<u64>> {
    let python::Value::List(items) = v else {
        bail!("{key} is not a list of widths");
    };
    items
        .iter()
        .map(|w| match w {
            python::Value::Number(x) if *x >= 1.0 && x.fract() == 0.0 => Ok(*x as u64),
            other => bail!("{key}: {other:?} is not a width"),
        })
        .collect()
}

fn policy_kwargs(s: &mut Sb3, v: &python::Value) -> anyhow::Result<()> {
    let python::Value::Call(name, args) = v else {
        bail!("policy_kwargs is not dict(...)");
    };
    if name != "dict" {
        bail!("policy_kwargs: {name}(...) is not dict(...)");
    }
    for (k, v) in args {
        match (k.as_str(), v) {
            ("log_std_init", python::Value::Number(x)) => s.log_std_init = *x,
            ("ortho_init", python::Value::Bool(b)) => s.ortho_init = *b,
            ("activation_fn", python::Value::Name(n)) => {
                s.tanh = match n.rsplit('.').next() {
                    Some("Tanh") => true,
                    Some("ReLU") => false,
                    _ => bail!("activation_fn = {n}: our networks use tanh or ReLU"),
                }
            }
            ("net_arch", python::Value::List(_)) => {
                s.pi = widths("net_arch", v)?;
                s.vf = s.pi.clone();
            }
            ("net_arch", python::Value::Call(d, parts)) if d == "dict" => {
                for (part, w) in parts {
                    match part.as_str() {
                        "pi" => s.pi = widths("net_arch.pi", w)?,
                        "vf" => s.vf = widths("net_arch.vf", w)?,
                        other => bail!("net_arch: {other} is not pi or vf"),
                    }
                }
            }
            ("squash_output" | "use_sde", python::Value::Bool(false)) => {}
            ("squash_output" | "use_sde", _) => bail!(
                "policy_kwargs {k}: our policy is an unsquashed diagonal Gaussian without \
                 state-dependent exploration"
            ),
            (other, v) => bail!("policy_kwargs {other} = {v:?}: not a setting this mapping knows"),
        }
    }
    Ok(())
}

/// One zoo setting: its key, its value as the file has it, our keys (TOML values) and a note.
/// One zoo key: its name, its value as the zoo wrote it, our keys it became, and a note.
type Row<'a> = (&'a str, String, Vec<(&'a str, String)>, &'a str);

/// The entry as our keys, with the table of what each zoo setting became.
fn map_entry(entry: &str, keys: &serde_yaml::Mapping) -> anyhow::Result<ZooMapping> {
    let s = read_entry(keys)?;
    let actors = format!("actors = {} (--actors wins)", s.n_envs);
    let mut rows: Vec<Row> = vec![("n_envs", s.n_envs.to_string(), vec![], &actors)];
    rows.extend(sampling_rows(&s));
    rows.extend(optimizer_rows(&s));
    rows.extend(model_rows(&s));
    rows.extend(sb3_rows());
    if let Some(n) = s.n_timesteps {
        rows.push((
            "n_timesteps",
            n.to_string(),
            vec![("total_timesteps", (n as u64).to_string())],
            "",
        ));
    }
    let sets = (rows.iter())
        .flat_map(|(_, _, ours, _)| ours.iter().map(|(k, v)| format!("{k}={v}")))
        .collect();
    let table = rows
        .into_iter()
        .map(|(key, zoo, ours, note)| {
            let text: Vec<String> = ours.iter().map(|(k, v)| format!("{k} = {v}")).collect();
            let ours = match (text.join(", "), note) {
                (text, "") => text,
                (text, note) if text.is_empty() => note.to_string(),
                (text, note) => format!("{text} ({note})"),
            };
            (key.to_string(), zoo, ours)
        })
        .collect();
    Ok(ZooMapping {
        entry: entry.to_string(),
        sets,
        actors: u32::try_from(s.n_envs).context("n_envs is too large")?,
        table,
    })
}

/// What is collected and how it is cut into minibatches and advantages.
fn sampling_rows(s: &Sb3) -> Vec<Row<'static>> {
    let rollout = s.n_steps * s.n_envs;
    // SB3 takes minibatches of batch_size from the rollout; a larger batch is the rollout.
    let batch = s.batch_size.min(rollout);
    let (f, int) = (toml_f64, |x: u64| x.to_string());
    vec![
        (
            "n_steps",
            int(s.n_steps),
            vec![("rollout_len", int(rollout))],
            "n_steps × n_envs",
        ),
        (
            "batch_size",
            int(s.batch_size),
            vec![("batch_size", int(batch)), ("batchify", "true".into())],
            "",
        ),
        (
            "n_epochs",
            int(s.n_epochs),
            vec![("n_updates_per_iteration", int(s.n_epochs))],
            "",
        ),
        (
            "gamma",
            s.gamma.to_string(),
            vec![("gamma", f(s.gamma))],
            "",
        ),
        (
            "gae_lambda",
            s.gae_lambda.to_string(),
            vec![
                ("gae_lambda", f(s.gae_lambda)),
                ("advantage_calc", "\"gae\"".into()),
            ],
            "",
        ),
    ]
}

/// SB3's schedule as ours: its text, the starting value, whether it decays linearly to 0.
fn as_ours(v: Schedule) -> (String, f64, bool) {
    match v {
        Schedule::Constant(x) => (x.to_string(), x, false),
        Schedule::Linear(x) => (format!("lin_{x}"), x, true),
    }
}

/// The optimizer and the loss.
fn optimizer_rows(s: &Sb3) -> Vec<Row<'static>> {
    let (lr_text, lr, lr_linear) = as_ours(s.learning_rate);
    let (clip_text, clip, anneal_clip) = as_ours(s.clip_range);
    let min_lr = if lr_linear { 0.0 } else { lr };
    let f = toml_f64;
    vec![
        (
            "learning_rate",
            lr_text,
            vec![
                ("lr", f(lr)),
                ("min_lr", f(min_lr)),
                ("lr_schedule", "\"linear\"".into()),
            ],
            "",
        ),
        (
            "clip_range",
            clip_text,
            vec![("clip", f(clip)), ("anneal_clip", anneal_clip.to_string())],
            "",
        ),
        (
            "ent_coef",
            s.ent_coef.to_string(),
            vec![("ent_coeff", f(s.ent_coef))],
            "",
        ),
        (
            "vf_coef",
            s.vf_coef.to_string(),
            vec![("vf_coef", f(2.0 * s.vf_coef))],
            "ours weighs ½·MSE, SB3 MSE",
        ),
        (
            "max_grad_norm",
            s.max_grad_norm.to_string(),
            vec![
                ("clip_grad", "true".into()),
                ("max_grad", f(s.max_grad_norm)),
                ("grad_clip", "\"joint\"".into()),
            ],
            "",
        ),
    ]
}

/// Normalization and the networks.
fn model_rows(s: &Sb3) -> Vec<Row<'static>> {
    let list = |w: &[u64]| {
        let items: Vec<String> = w.iter().map(u64::to_string).collect();
        format!("[{}]", items.join(", "))
    };
    let f = toml_f64;
    vec![
        (
            "normalize",
            format!("norm_obs {}, norm_reward {}", s.norm_obs, s.norm_reward),
            vec![
                ("normalize_obs", s.norm_obs.to_string()),
                ("normalize_reward", s.norm_reward.to_string()),
                ("reward_norm_reset", "\"episode\"".into()),
                ("reward_norm_order", "\"lockstep\"".into()),
            ],
            "",
        ),
        (
            "net_arch",
            format!("pi {}, vf {}", list(&s.pi), list(&s.vf)),
            vec![
                ("policy_hidden", list(&s.pi)),
                ("value_hidden", list(&s.vf)),
            ],
            "",
        ),
        (
            "activation_fn",
            if s.tanh { "Tanh" } else { "ReLU" }.into(),
            vec![("tanh_acts", s.tanh.to_string())],
            "",
        ),
        (
            "log_std_init",
            s.log_std_init.to_string(),
            vec![
                ("std_start", f(s.log_std_init.exp())),
                ("learn_std", "true".into()),
            ],
            "std_start = exp(log_std_init)",
        ),
        (
            "ortho_init",
            s.ortho_init.to_string(),
            vec![("ortho_init", s.ortho_init.to_string())],
            "",
        ),
    ]
}

/// What SB3's PPO always does, whatever the entry says.
fn sb3_rows() -> Vec<Row<'static>> {
    vec![(
        "(SB3's PPO)",
        String::new(),
        vec![
            ("clip_vloss", "false".into()),
            ("max_kl_divergence", "inf".into()),
            ("normalize_advantages", "true".into()),
            // PyTorch's std(): Bessel-corrected.
            ("advantage_std", "\"sample\"".into()),
            ("recompute_advantages", "false".into()),
            ("normalize_value", "false".into()),
            // SB3 collects and updates in turn; --set max_policy_lag=1 pipelined=true after.
            ("max_policy_lag", "0".into()),
            ("pipelined", "false".into()),
        ],
        "always",
    )]
}

/// A float as TOML writes it (always with a point or an exponent).
fn toml_f64(x: f64) -> String {
    toml::Value::Float(x).to_string()
}

/// The mapping table `up --dry-run` prints.
pub fn describe(m: &ZooMapping) -> String {
    let mut out = format!("# rl-zoo entry {} → ours\n", m.entry);
    for (k, zoo, ours) in &m.table {
        out.push_str(&format!("# {k:<14} {zoo:<28} → {ours}\n"));
    }
    out
}
