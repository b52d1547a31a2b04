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
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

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

/// Writes `parts` into `dir/ckpt-<gradient steps>` and points `dir/latest` at it, in
/// a thread of its own so that a directory that blocks (a hung mount) costs the caller
/// at most `timeout`. What the parts hold is copied first, so the caller may go on
/// changing them.
pub fn save(
    dir: &Path,
    meta: &Meta,
    cfg: &Config,
    parts: &[(&str, &dyn Component)],
    timeout: Duration,
) -> Result<PathBuf> {
    let mut states = Vec::with_capacity(parts.len());
    for (name, part) in parts {
        let mut state = State::default();
        part.save(&mut state).with_context(|| format!("saving {name}"))?;
        let copied = tch::no_grad(|| state.tensors.iter().map(|(k, t)| (k.clone(), t.detach().copy())).collect());
        states.push((name.to_string(), State { tensors: copied, values: state.values }));
    }
    let (dir, meta, config) = (dir.to_path_buf(), meta.clone(), cfg.to_toml());
    let shown = dir.display().to_string();
    within(timeout, &format!("writing a checkpoint into {shown}"), move || write(&dir, &meta, &config, states))
}

/// Runs `f` in a thread of its own and waits at most `timeout` for it. On time out `f`
/// is left running: a thread blocked in the kernel cannot be stopped, only not waited on.
pub fn within<T: Send + 'static>(
    timeout: Duration,
    what: &str,
    f: impl FnOnce() -> Result<T> + Send + 'static,
) -> Result<T> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new().name("checkpoint-io".into()).spawn(move || {
        let _ = tx.send(f());
    })?;
    match rx.recv_timeout(timeout) {
        Ok(result) => result,
        Err(_) => bail!("{what} took more than {} s; gave up on it (is the filesystem hung?)", timeout.as_secs()),
    }
}

fn write(dir: &Path, meta: &Meta, config: &str, states: Vec<(String, State)>) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = format!("ckpt-{:09}", meta.gradient_steps);
    static SAVES: AtomicU64 = AtomicU64::new(0);
    let tmp = dir.join(format!("{TMP}{name}-{}-{}", std::process::id(), SAVES.fetch_add(1, Ordering::Relaxed)));
    let written = write_into(dir, &tmp, &name, meta, config, states);
    if written.is_err() {
        // What a failed save wrote would only fill a full disk further.
        let _ = std::fs::remove_dir_all(&tmp);
        let _ = std::fs::remove_file(dir.join(LATEST_TMP));
    }
    written
}

fn write_into(
    dir: &Path,
    tmp: &Path,
    name: &str,
    meta: &Meta,
    config: &str,
    states: Vec<(String, State)>,
) -> Result<PathBuf> {
    std::fs::create_dir_all(tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut values = toml::Table::new();
    for (part, state) in states {
        if !state.tensors.is_empty() {
            let named: Vec<(&str, &Tensor)> = state.tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
            // Serialised in memory and written here: libtorch writing a file itself aborts
            // the process when the disk is full (its writer throws from a destructor).
            let mut bytes = Vec::new();
            Tensor::save_multi_to_stream(&named, &mut bytes).map_err(|e| torch_error(&part, e))?;
            let path = tmp.join(format!("{part}.ot"));
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        values.insert(part, toml::Value::Table(state.values));
    }
    let put = |file: &str, text: &str| {
        let path = tmp.join(file);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    put("state.toml", &toml::to_string(&values)?)?;
    put("meta.toml", &toml::to_string(meta)?)?;
    put("config.toml", config)?;
    sync_dir(tmp)?;
    let final_dir = dir.join(name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(tmp, &final_dir).context("renaming the checkpoint into place")?;
    let latest_tmp = dir.join(LATEST_TMP);
    std::fs::write(&latest_tmp, format!("{name}\n")).with_context(|| format!("writing {}", latest_tmp.display()))?;
    std::fs::File::open(&latest_tmp)?.sync_all()?;
    std::fs::rename(&latest_tmp, dir.join("latest"))?;
    sync_dir(dir)?;
    prune(dir, name, KEEP);
    Ok(final_dir)
}

/// Where a save writes before its rename; a `kill -9` mid-save leaves one behind.
const TMP: &str = ".tmp-";
const LATEST_TMP: &str = ".latest.tmp";

/// Removes what interrupted saves left in `dir` (`latest` never names it). Returns how
/// many it removed.
pub fn clean(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if name.starts_with(TMP) || name == LATEST_TMP {
            let path = entry.path();
            let gone = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
            removed += gone.is_ok() as usize;
        }
    }
    removed
}

/// The checkpoint `dir/latest` names, or `None` where there is none. It must name a
/// checkpoint folder of `dir` itself (`ckpt-<digits>`), never a path elsewhere.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    let file = dir.join("latest");
    match std::fs::metadata(&file) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", file.display())),
        Ok(m) if !m.is_file() => bail!("{} is not a regular file", file.display()),
        Ok(_) => {}
    }
    let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let name = text.trim();
    let digits = name.strip_prefix("ckpt-").unwrap_or_default();
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        bail!("{} names {name:?}, not a checkpoint folder of its own (ckpt-<step>)", file.display());
    }
    Ok(Some(dir.join(name)))
}

/// The checkpoint `path` names: a checkpoint folder, or a checkpoint directory standing
/// for its latest; `None` if it is neither.
pub fn find(path: &Path) -> Option<PathBuf> {
    let path = match latest(path) {
        Ok(Some(newest)) => newest,
        _ => path.to_path_buf(),
    };
    path.join("meta.toml").is_file().then_some(path)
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
            let file = path.join(file);
            std::fs::read_to_string(regular(&file)?).with_context(|| format!("reading {}", file.display()))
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
        if self.config.sac != cfg.sac && cfg.agent != crate::config::AgentKind::Dreamer {
            bail!(
                "the checkpoint's sac config differs from this server's:\n  checkpoint: {:?}\n  server:     {:?}",
                self.config.sac,
                cfg.sac
            );
        }
        check_compatible(&self.config.model, &cfg.model)
    }

    /// Loads every one of `parts`; each must be in the checkpoint.
    pub fn load(&self, parts: &mut [(&str, &mut dyn Component)], device: Device) -> Result<()> {
        let text = std::fs::read_to_string(regular(&self.path.join("state.toml"))?).context("reading state.toml")?;
        let mut values: toml::Table = toml::from_str(&text).context("parsing state.toml")?;
        for (name, part) in parts.iter_mut() {
            let Some(toml::Value::Table(values)) = values.remove(*name) else {
                bail!("the checkpoint has no {name}");
            };
            let file = self.path.join(format!("{name}.ot"));
            let tensors = if file.exists() {
                Tensor::load_multi_with_device(regular(&file)?, device)
                    .map_err(|e| torch_error(&format!("{name}.ot"), e))?
            } else {
                vec![]
            };
            let state = State { tensors: tensors.into_iter().collect(), values };
            part.load(&state).with_context(|| format!("loading {name}"))?;
        }
        Ok(())
    }
}

/// `path` if it is a regular file. Anything else (a FIFO, a device) could block a reader
/// forever, so it is refused before it is opened.
fn regular(path: &Path) -> Result<&Path> {
    let meta = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    if !meta.is_file() {
        bail!("{} is not a regular file", path.display());
    }
    Ok(path)
}

/// libtorch's errors end in a C++ stack trace: a client gets the first line.
fn torch_error(what: &str, e: tch::TchError) -> anyhow::Error {
    let text = e.to_string();
    anyhow::anyhow!("{what}: {}", text.lines().next().unwrap_or_default())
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
            last = save(&dir, &meta(step), &cfg, &[("a", &a), ("b", &b)], Duration::from_secs(30)).unwrap();
        }
        assert_eq!(latest(&dir).unwrap(), Some(last.clone()));
        assert_eq!((find(&dir), find(&last)), (Some(last.clone()), Some(last.clone())));
        assert_eq!(find(&dir.join("nothing")), None);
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

    /// A fresh folder with one checkpoint of a toy at `step`: the folder and the checkpoint.
    fn one_checkpoint(name: &str, step: u64) -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("reswm-checkpoint-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (cfg, toy) = (Config::preset("tiny").unwrap(), Toy { w: vec![1.0], n: 1 });
        let path = save(&dir, &meta(step), &cfg, &[("a", &toy)], Duration::from_secs(30)).unwrap();
        (dir, path)
    }

    #[test]
    fn what_a_save_leaves_behind_is_cleaned_and_latest_stays_inside_its_folder() {
        let (dir, kept) = one_checkpoint("clean", 7);
        std::fs::create_dir_all(dir.join(".tmp-ckpt-000000009-123-0")).unwrap();
        std::fs::write(dir.join(".latest.tmp"), "ckpt-000000009").unwrap();
        assert_eq!(clean(&dir), 2);
        assert_eq!(clean(&dir), 0);
        assert_eq!(latest(&dir).unwrap(), Some(kept.clone()));
        assert!(Saved::open(&kept).is_ok());
        for bad in ["../elsewhere", "/etc", "ckpt-", "ckpt-12/../../x"] {
            std::fs::write(dir.join("latest"), bad).unwrap();
            let err = latest(&dir).unwrap_err();
            assert!(format!("{err:#}").contains("not a checkpoint folder of its own"), "{bad}: {err:#}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_fifo_is_refused_before_it_is_opened() {
        let (dir, path) = one_checkpoint("fifo", 1);
        std::fs::remove_file(path.join("a.ot")).unwrap();
        let fifo = std::ffi::CString::new(path.join("a.ot").to_str().unwrap()).unwrap();
        // SAFETY: mkfifo only creates a file from a valid C string.
        assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o600) }, 0);
        let start = std::time::Instant::now();
        let mut back = Toy { w: vec![], n: 0 };
        let err = Saved::open(&path).unwrap().load(&mut [("a", &mut back)], Device::Cpu).unwrap_err();
        assert!(format!("{err:#}").contains("not a regular file"), "{err:#}");
        assert!(start.elapsed() < Duration::from_secs(5));
        // And a write that blocks is given up on in time.
        let err = within(Duration::from_millis(100), "waiting", || -> Result<()> {
            std::thread::sleep(Duration::from_secs(2));
            Ok(())
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("waiting took more than 0 s"), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
