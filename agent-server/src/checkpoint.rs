//! Checkpoints: one folder per save holding the state of every component a run registers
//! (the agent's weights and optimiser moments, its return normaliser, the sampler's RNG,
//! the counters), as dreamerv3's checkpoint object holds the agent and the replay. Each
//! component saves and loads its own state; this module only lays it out on disk:
//!
//! ```text
//! DIR/latest               the name of the newest complete checkpoint
//! DIR/ckpt-<step>/meta.toml     agent family, env spec, gradient step
//!                 config.toml   the server's resolved config
//!                 state.toml    every component's plain values, a table each
//!                 <name>.ot     every component's tensors, a file each
//! ```
//!
//! A checkpoint is written into a temporary folder and renamed when complete, then
//! `latest` is replaced atomically, so `latest` only ever names a whole checkpoint; the
//! newest three are kept.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use tch::{nn, Device, Tensor};

use crate::config::{Config, ModelConfig};
use crate::spec::EnvSpec;

/// Checkpoints kept in a folder.
const KEEP: usize = 3;

/// Something whose state a checkpoint holds.
pub trait Component {
    fn save(&self, state: &mut State) -> Result<()>;
    fn load(&mut self, state: &State) -> Result<()>;
}

/// One component's saved state: named tensors and plain values.
#[derive(Default)]
pub struct State {
    pub tensors: BTreeMap<String, Tensor>,
    pub values: toml::Table,
}

impl State {
    pub fn put(&mut self, key: &str, value: impl Serialize) -> Result<()> {
        self.values.insert(key.into(), toml::Value::try_from(value).with_context(|| format!("saving {key}"))?);
        Ok(())
    }

    pub fn get<T: DeserializeOwned>(&self, key: &str) -> Result<T> {
        let v = self.values.get(key).with_context(|| format!("the checkpoint lacks {key}"))?;
        v.clone().try_into().with_context(|| format!("reading {key}"))
    }

    pub fn tensor(&self, key: &str) -> Result<&Tensor> {
        self.tensors.get(key).with_context(|| format!("the checkpoint lacks tensor {key}"))
    }
}

/// What a checkpoint is of: read before any component is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    pub agent: String,
    pub spec: EnvSpec,
    pub gradient_steps: u64,
}

/// Writes `parts` into `dir/ckpt-<gradient steps>` and points `dir/latest` at it.
pub fn save(dir: &Path, meta: &Meta, cfg: &Config, parts: &[(&str, &dyn Component)]) -> Result<PathBuf> {
    let mut states = Vec::with_capacity(parts.len());
    for (name, part) in parts {
        let mut state = State::default();
        part.save(&mut state).with_context(|| format!("saving {name}"))?;
        states.push((*name, state));
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = format!("ckpt-{:09}", meta.gradient_steps);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    let mut values = toml::Table::new();
    for (part, state) in states {
        if !state.tensors.is_empty() {
            let named: Vec<(&str, &Tensor)> = state.tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
            Tensor::save_multi(&named, tmp.join(format!("{part}.ot"))).with_context(|| format!("saving {part}"))?;
        }
        values.insert(part.into(), toml::Value::Table(state.values));
    }
    std::fs::write(tmp.join("state.toml"), toml::to_string(&values)?)?;
    std::fs::write(tmp.join("meta.toml"), toml::to_string(meta)?)?;
    std::fs::write(tmp.join("config.toml"), cfg.to_toml())?;
    sync_dir(&tmp)?;
    let final_dir = dir.join(&name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).context("renaming the checkpoint into place")?;
    let latest_tmp = dir.join(".latest.tmp");
    std::fs::write(&latest_tmp, format!("{name}\n"))?;
    std::fs::File::open(&latest_tmp)?.sync_all()?;
    std::fs::rename(&latest_tmp, dir.join("latest"))?;
    sync_dir(dir)?;
    prune(dir, &name, KEEP);
    Ok(final_dir)
}

/// The checkpoint `dir/latest` names, or `None` where there is none.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    match std::fs::read_to_string(dir.join("latest")) {
        Ok(name) => Ok(Some(dir.join(name.trim()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}/latest", dir.display())),
    }
}

/// A checkpoint folder, opened: what it is of, ready to load into components.
pub struct Saved {
    pub path: PathBuf,
    pub meta: Meta,
    pub config: Config,
}

impl Saved {
    pub fn open(path: &Path) -> Result<Saved> {
        let read = |file: &str| {
            std::fs::read_to_string(path.join(file)).with_context(|| format!("reading {}/{file}", path.display()))
        };
        let config = toml::from_str(&read("config.toml")?).context("parsing the checkpoint's config")?;
        let meta = toml::from_str(&read("meta.toml")?).context("parsing the checkpoint's meta.toml")?;
        Ok(Saved { path: path.to_path_buf(), meta, config })
    }

    /// Whether this checkpoint loads into a server running `agent` with `cfg`.
    pub fn check(&self, agent: &str, cfg: &Config) -> Result<()> {
        if self.meta.agent != agent {
            bail!("the checkpoint is of agent {:?} and this server runs {agent:?}", self.meta.agent);
        }
        check_compatible(&self.config.model, &cfg.model)
    }

    /// Loads every one of `parts`; each must be in the checkpoint.
    pub fn load(&self, parts: &mut [(&str, &mut dyn Component)], device: Device) -> Result<()> {
        let text = std::fs::read_to_string(self.path.join("state.toml")).context("reading state.toml")?;
        let mut values: toml::Table = toml::from_str(&text).context("parsing state.toml")?;
        for (name, part) in parts.iter_mut() {
            let Some(toml::Value::Table(values)) = values.remove(*name) else {
                bail!("the checkpoint has no {name}");
            };
            let file = self.path.join(format!("{name}.ot"));
            let tensors = if file.exists() {
                Tensor::load_multi_with_device(&file, device).with_context(|| format!("loading {name}.ot"))?
            } else {
                vec![]
            };
            let state = State { tensors: tensors.into_iter().collect(), values };
            part.load(&state).with_context(|| format!("loading {name}"))?;
        }
        Ok(())
    }
}

/// A model's weights. A blown-up model is refused, so it never replaces the last good
/// checkpoint.
impl Component for nn::VarStore {
    fn save(&self, state: &mut State) -> Result<()> {
        for (name, t) in self.variables() {
            if !bool::try_from(t.isfinite().all())? {
                bail!("refusing to checkpoint: weight {name} has non-finite values");
            }
            state.tensors.insert(name, t.shallow_clone());
        }
        Ok(())
    }

    fn load(&mut self, state: &State) -> Result<()> {
        for (name, mut t) in self.variables() {
            let src = state.tensor(&name)?;
            anyhow::ensure!(src.size() == t.size(), "{name}: shape {:?}, expected {:?}", src.size(), t.size());
            tch::no_grad(|| t.copy_(src));
        }
        Ok(())
    }
}

/// A checkpoint loads only into a server whose model is configured the same way.
pub fn check_compatible(saved: &ModelConfig, running: &ModelConfig) -> Result<()> {
    if saved.variant != running.variant {
        bail!(
            "the checkpoint is of variant {:?} and this server runs variant {:?}: \
             start the server with --set model.variant=\"{}\" to load it",
            saved.variant.name(),
            running.variant.name(),
            saved.variant.name()
        );
    }
    // The weights are float32 whatever the layers compute in, so that may differ.
    let same = ModelConfig { conv_dtype: running.conv_dtype, dense_dtype: running.dense_dtype, ..saved.clone() };
    if &same != running {
        bail!(
            "the checkpoint's model config differs from this server's:\n  checkpoint: {saved:?}\n  server:     {running:?}"
        );
    }
    Ok(())
}

fn sync_dir(dir: &Path) -> Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_file() {
            std::fs::File::open(&path)?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// Keeps the newest `keep` checkpoints (and always `current`).
fn prune(dir: &Path, current: &str, keep: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut names: Vec<String> =
        entries.filter_map(|e| e.ok()?.file_name().into_string().ok()).filter(|n| n.starts_with("ckpt-")).collect();
    names.sort();
    let excess = names.len().saturating_sub(keep);
    for name in names.into_iter().take(excess) {
        if name != current {
            let _ = std::fs::remove_dir_all(dir.join(name));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A component with a tensor and a value.
    #[derive(Debug, PartialEq)]
    struct Toy {
        w: Vec<f32>,
        n: u64,
    }

    impl Component for Toy {
        fn save(&self, state: &mut State) -> Result<()> {
            state.tensors.insert("w".into(), Tensor::from_slice(&self.w));
            state.put("n", self.n as i64)
        }

        fn load(&mut self, state: &State) -> Result<()> {
            self.w = Vec::<f32>::try_from(state.tensor("w")?)?;
            self.n = state.get::<i64>("n")? as u64;
            Ok(())
        }
    }

    fn meta(step: u64) -> Meta {
        Meta { agent: "toy".into(), spec: crate::learn::learner::tests::vector_spec(), gradient_steps: step }
    }

    #[test]
    fn components_round_trip_and_only_the_newest_three_stay() {
        let dir = std::env::temp_dir().join(format!("reswm-checkpoint-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = Config::preset("tiny").unwrap();
        assert_eq!(latest(&dir).unwrap(), None);
        let mut last = PathBuf::new();
        for step in 1..=5 {
            let (a, b) = (Toy { w: vec![step as f32, 2.0], n: step }, Toy { w: vec![], n: 100 + step });
            last = save(&dir, &meta(step), &cfg, &[("a", &a), ("b", &b)]).unwrap();
        }
        assert_eq!(latest(&dir).unwrap(), Some(last.clone()));
        let kept: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .filter(|n| n.starts_with("ckpt-"))
            .collect();
        assert_eq!(kept.len(), 3, "{kept:?}");

        let saved = Saved::open(&last).unwrap();
        assert_eq!(saved.meta, meta(5));
        assert!(saved.check("toy", &cfg).is_ok());
        assert!(format!("{:#}", saved.check("other", &cfg).unwrap_err()).contains("\"other\""));
        let (mut a, mut b) = (Toy { w: vec![], n: 0 }, Toy { w: vec![9.0], n: 0 });
        saved.load(&mut [("a", &mut a), ("b", &mut b)], Device::Cpu).unwrap();
        assert_eq!((a, b), (Toy { w: vec![5.0, 2.0], n: 5 }, Toy { w: vec![], n: 105 }));
        // A component the checkpoint does not hold is an error naming it.
        let mut c = Toy { w: vec![], n: 0 };
        let err = saved.load(&mut [("c", &mut c)], Device::Cpu).unwrap_err();
        assert!(format!("{err:#}").contains("no c"), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
