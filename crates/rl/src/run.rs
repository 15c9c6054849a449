//! A training run's folder: what was trained (`run.json`), crash-safe
//! checkpoints, per-update metrics (`metrics.jsonl`), the reward curve
//! (`reward.png`) and the best parameters found.
//!
//! ```text
//! runs/NAME/run.json            scene, mesh, target, Blender, their SHA-256, stages
//! runs/NAME/ckpt/latest         name of the newest complete checkpoint
//! runs/NAME/ckpt/step-00001024/ weights.safetensors, agent.json, checkpoint.json
//!                               (a step saved twice: step-00001024-r1, never rewritten)
//! runs/NAME/metrics.jsonl       one JSON object per PPO update (SB3's names where they mean the same)
//! runs/NAME/progress.csv        the same as a table, as SB3's CSV logger writes it
//! runs/NAME/reward.png          mean episode reward against steps, per stage
//! runs/NAME/best.json           the run's lowest KL, its stage and step, its parameters
//! runs/NAME/best_params.json    those parameters alone (a `render --params` file); best.png
//! runs/NAME/renders/            the workers' output folder
//! runs/NAME/.lock               held (flock) by the one trainer using the folder
//! ```
//! A checkpoint is written into a temporary folder, synced, renamed into
//! place, and only then named in `latest` (itself replaced atomically), so a
//! crash at any moment leaves the previous checkpoint loadable. A resumed run
//! drops the metrics lines past its checkpoint (they are trained again) and
//! the temporaries a crash left behind.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

#[cfg(feature = "torch")]
use super::ppo::Ppo;
use super::twin_env::Best;
use super::RlError;
use super::UpdateStats;
use tgv_metrology::io_util::{write_atomically, FolderLock};
use tgv_report::figure::{LineChart, Mark, Series};

/// Checkpoints kept besides the newest.
#[cfg(feature = "torch")]
const KEEP_OLD: usize = 2;

pub fn sha256_file(path: &Path) -> Result<String, RlError> {
    let bytes = std::fs::read(path)?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

/// What a run trains on; the stages list grows with each resume.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    pub scene: PathBuf,
    pub scene_sha256: String,
    pub mesh: PathBuf,
    pub target: PathBuf,
    pub target_sha256: String,
    pub blender: PathBuf,
    pub workers: usize,
    pub episode_length: usize,
    pub samples: Option<u32>,
    /// What the agent observes and minimises (runs before it: the paper's histogram).
    #[serde(default)]
    pub reward: tgv_align::Reward,
    /// How the reward follows from that distance (runs before it: the paper's −d).
    #[serde(default)]
    pub reward_scale: crate::twin_env::RewardScale,
    /// The hole mask given with `--mask` (None: rendered when the reward needs one).
    #[serde(default)]
    pub mask: Option<PathBuf>,
    /// A target-conditioned run's bank and step (`train --conditioned`), as
    /// its last stage had them; None: the paper's run on one target.
    #[serde(default)]
    pub conditioned: Option<Conditioning>,
    pub stages: Vec<StageInfo>,
}

/// How a target-conditioned run trains (`rl::ConditionedTwinEnv`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Conditioning {
    /// Targets in the bank, rendered at the start of each stage.
    pub bank: usize,
    /// Seeds the bank's parameter sets: the same seed, the same bank.
    pub bank_seed: u64,
    /// How far an action of ±1 moves a parameter in the normalised box.
    pub step_size: f64,
    /// Epochs of behaviour cloning on the bank's demonstrations before the
    /// stage's first rollout (0: none, as runs before the option had).
    #[serde(default)]
    pub clone_epochs: usize,
}

impl Default for Conditioning {
    fn default() -> Self {
        // A bank of 1,024 cloned for 10 epochs: in 32 renders 2 × the KL of
        // CMA-ES's 500 with 256 targets, 1.05 × with 1,024 (BENCHMARKS,
        // "Behaviour cloning from the bank").
        Self {
            bank: 1024,
            bank_seed: 2026,
            step_size: crate::ConditionedOptions::default().step_size,
            clone_epochs: 10,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageInfo {
    pub name: String,
    pub scene: PathBuf,
    pub scene_sha256: String,
    pub learning_rate: f64,
    pub start_step: u64,
    pub steps: u64,
    /// The Blender build that rendered this stage (its worker's `hello`);
    /// another build renders the same parameters differently.
    #[serde(default)]
    pub blender_build: String,
    /// Cycles' device for this stage (CPU and GPU renders differ slightly).
    #[serde(default)]
    pub device: tgv_render::Device,
    #[serde(default)]
    pub reward: tgv_align::Reward,
    /// A conditioned run's bank, step and cloning in this stage.
    #[serde(default)]
    pub conditioned: Option<Conditioning>,
    /// How the policy was fitted to this stage's bank before its first
    /// rollout (None: no cloning, PPO from where it stood).
    #[serde(default)]
    pub behaviour_cloning: Option<crate::CloneStats>,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MetricsLine {
    pub stage: String,
    #[serde(flatten)]
    pub stats: UpdateStats,
    #[serde(deserialize_with = "super::stats::nan_for_null")]
    pub mean_kl: f64,
    /// NaN (null in JSON) where the env keeps no best (a conditioned run).
    #[serde(deserialize_with = "super::stats::nan_for_null")]
    pub best_kl: f64,
    pub best_params: std::collections::BTreeMap<String, f64>,
    pub wall_seconds: f64,
}

impl MetricsLine {
    fn csv_header() -> String {
        format!("stage,{},mean_kl,best_kl,wall_seconds", UpdateStats::CSV_HEADER)
    }

    fn csv_row(&self) -> String {
        let stage = format!("\"{}\"", self.stage.replace('"', "\"\""));
        format!("{stage},{},{},{},{}", self.stats.csv_row(), self.mean_kl, self.best_kl, self.wall_seconds)
    }
}

/// Appends `line` to the file at `path`, after `header` where the file is
/// new. A crash mid-line left no newline: that line is ended first, or this
/// one would join it.
fn append_line(path: &Path, line: &str, header: Option<&str>) -> Result<(), RlError> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::OpenOptions::new().create(true).read(true).append(true).open(path)?;
    let mut last = [b'\n'];
    let mut text = String::new();
    if f.metadata()?.len() > 0 {
        f.seek(SeekFrom::End(-1))?;
        f.read_exact(&mut last)?;
    } else if let Some(h) = header {
        text = format!("{h}\n");
    }
    if last[0] != b'\n' {
        text.push('\n');
    }
    text += line;
    text.push('\n');
    f.write_all(text.as_bytes())?;
    Ok(())
}

/// `best.json`: the lowest KL of the run so far, where, and its parameters.
#[derive(Debug, Serialize, Deserialize)]
pub struct BestRecord {
    pub kl: f64,
    /// KL at the scene's default parameters, where every episode starts.
    pub initial_kl: f64,
    pub stage: String,
    pub total_steps: u64,
    pub params: tgv_render::Physical,
}

/// A run folder: read-only ([`RunDir::at`]) or held for training ([`RunDir::open`]).
pub struct RunDir {
    pub dir: PathBuf,
    /// Held while training: a second trainer is refused.
    _lock: Option<FolderLock>,
    /// The KL in `best.json` (None: no file yet), kept current.
    recorded_best: Option<f64>,
}

impl RunDir {
    /// A run folder to read (`run.json`, metrics, `best.json`), not to train in.
    pub fn at(dir: &Path) -> Self {
        Self { dir: dir.to_owned(), _lock: None, recorded_best: None }
    }

    /// Opens (or creates) a run folder for training: locks it (a second
    /// trainer is refused with the holder's pid) and removes the temporary
    /// files and folders a crashed trainer left.
    pub fn open(dir: &Path) -> Result<Self, RlError> {
        let lock = FolderLock::acquire(dir).map_err(|e| RlError::Env(e.to_string()))?;
        std::fs::create_dir_all(dir.join("ckpt"))?;
        std::fs::create_dir_all(dir.join("renders"))?;
        for folder in [dir.to_owned(), dir.join("ckpt")] {
            for entry in std::fs::read_dir(&folder)?.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with(".tmp-") {
                    std::fs::remove_dir_all(entry.path())?;
                } else if name.starts_with('.') && name.ends_with(".part") {
                    std::fs::remove_file(entry.path())?;
                }
            }
        }
        let recorded_best = std::fs::read_to_string(dir.join("best.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<BestRecord>(&t).ok())
            .map(|r| r.kl);
        Ok(Self { dir: dir.to_owned(), _lock: Some(lock), recorded_best })
    }

    pub fn renders(&self) -> PathBuf {
        self.dir.join("renders")
    }

    pub fn write_info(&self, info: &RunInfo) -> Result<(), RlError> {
        let json = serde_json::to_string_pretty(info)?;
        write_atomically(&self.dir.join("run.json"), |w| w.write_all(json.as_bytes()))?;
        Ok(())
    }

    pub fn read_info(&self) -> Result<RunInfo, RlError> {
        let path = self.dir.join("run.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| RlError::Checkpoint { path: path.clone(), message: e.to_string() })?;
        serde_json::from_str(&text).map_err(|e| RlError::Checkpoint { path, message: e.to_string() })
    }

    /// Saves the agent as the newest checkpoint and prunes old ones.
    #[cfg(feature = "torch")]
    pub fn save_checkpoint(&self, agent: &Ppo, info: &RunInfo) -> Result<PathBuf, RlError> {
        let ckpt = self.dir.join("ckpt");
        // A step saved twice (the end of a stage right after its last
        // update's checkpoint) gets a new folder: a folder that `latest` may
        // name is never rewritten or half-deleted.
        let base = format!("step-{:010}", agent.total_steps);
        let name = std::iter::once(base.clone())
            .chain((1..).map(|n| format!("{base}-r{n}")))
            .find(|n| !ckpt.join(n).exists())
            .expect("a free name");
        let tmp = ckpt.join(format!(".tmp-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        agent.save(&tmp)?;
        let json = serde_json::to_string_pretty(info)?;
        std::fs::write(tmp.join("checkpoint.json"), json)?;
        for f in std::fs::read_dir(&tmp)? {
            std::fs::File::open(f?.path())?.sync_all()?;
        }
        let final_dir = ckpt.join(&name);
        std::fs::rename(&tmp, &final_dir)?;
        write_atomically(&ckpt.join("latest"), |w| writeln!(w, "{name}"))?;
        let mut all: Vec<PathBuf> = std::fs::read_dir(&ckpt)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-")))
            .collect();
        all.sort();
        for old in all.iter().rev().skip(KEEP_OLD + 1) {
            let _ = std::fs::remove_dir_all(old);
        }
        Ok(final_dir)
    }

    /// Writes `best.json`, `best_params.json` and `best.png` when `best` beats
    /// the run's recorded best (over all its stages), each file atomically.
    pub fn record_best(&mut self, best: &Best, stage: &str, total_steps: u64) -> Result<(), RlError> {
        if self.recorded_best.is_some_and(|kl| kl <= best.kl) {
            return Ok(());
        }
        // The image first: a best.json always describes the best.png beside it.
        let tmp = self.dir.join(".best.png.part");
        std::fs::copy(&best.image, &tmp)?;
        std::fs::rename(&tmp, self.dir.join("best.png"))?;
        let record = BestRecord {
            kl: best.kl,
            initial_kl: best.initial_kl,
            stage: stage.to_string(),
            total_steps,
            params: best.physical.clone(),
        };
        let files = [
            ("best_params.json", serde_json::to_string_pretty(&best.physical)?),
            ("best.json", serde_json::to_string_pretty(&record)?),
        ];
        for (name, text) in files {
            write_atomically(&self.dir.join(name), |w| writeln!(w, "{text}"))?;
        }
        self.recorded_best = Some(best.kl);
        Ok(())
    }

    /// `best.json`, as the last checkpoint left it.
    pub fn read_best(&self) -> Result<BestRecord, RlError> {
        let path = self.dir.join("best.json");
        let bad = |message: String| RlError::Checkpoint { path: path.clone(), message };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(format!("{e}: train the run first")))?;
        serde_json::from_str(&text).map_err(|e| bad(e.to_string()))
    }

    /// Appends one metrics line, and its row of `progress.csv`.
    pub fn record(&self, line: &MetricsLine) -> Result<(), RlError> {
        append_line(&self.dir.join("metrics.jsonl"), &serde_json::to_string(line)?, None)?;
        append_line(&self.dir.join("progress.csv"), &line.csv_row(), Some(&MetricsLine::csv_header()))?;
        Ok(())
    }

    /// Keeps the metrics up to `total_steps`: a resumed run trains the
    /// updates after its checkpoint again, and records them again.
    pub fn truncate_metrics(&self, total_steps: u64) -> Result<(), RlError> {
        let kept: Vec<MetricsLine> =
            self.read_metrics()?.into_iter().filter(|m| m.stats.total_steps <= total_steps).collect();
        let (mut json, mut csv) = (String::new(), MetricsLine::csv_header() + "\n");
        for m in &kept {
            json += &serde_json::to_string(m)?;
            json.push('\n');
            csv += &m.csv_row();
            csv.push('\n');
        }
        write_atomically(&self.dir.join("metrics.jsonl"), |w| w.write_all(json.as_bytes()))?;
        write_atomically(&self.dir.join("progress.csv"), |w| w.write_all(csv.as_bytes()))?;
        Ok(())
    }

    pub fn read_metrics(&self) -> Result<Vec<MetricsLine>, RlError> {
        let path = self.dir.join("metrics.jsonl");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(e.into()),
        };
        // A crash can cut the last line short: it is skipped.
        Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
    }

    /// The reward curve (the paper's Fig. 4), one series per stage; `return_is`
    /// says what an episode's return measures (the paper's: "−Σ KL").
    pub fn draw_reward_curve(&self, return_is: &str) -> Result<(), RlError> {
        let metrics = self.read_metrics()?;
        let mut stages: Vec<String> = Vec::new();
        for m in &metrics {
            if !stages.contains(&m.stage) {
                stages.push(m.stage.clone());
            }
        }
        let series = stages
            .iter()
            .map(|stage| Series {
                name: format!("{stage}: mean episode reward ({return_is})"),
                points: metrics
                    .iter()
                    .filter(|m| &m.stage == stage && m.stats.mean_episode_reward.is_finite())
                    .map(|m| (m.stats.total_steps as f64, m.stats.mean_episode_reward))
                    .collect(),
                mark: Mark::LineAndDots,
            })
            .collect();
        let chart = LineChart {
            title: "PPO optical alignment: mean episode reward".into(),
            x_label: "environment steps (renders)".into(),
            y_label: "mean episode reward".into(),
            series,
        };
        chart.write_png(&self.dir.join("reward.png"), (1000, 600)).map_err(|e| RlError::Env(e.to_string()))
    }
}

/// What the run of checkpoint `ckpt` trained on (its `checkpoint.json`).
pub fn checkpoint_info(ckpt: &Path) -> Result<RunInfo, RlError> {
    let bad = |message: String| RlError::Checkpoint { path: ckpt.to_owned(), message };
    let text = std::fs::read_to_string(ckpt.join("checkpoint.json"))
        .map_err(|e| bad(format!("reading checkpoint.json: {e}")))?;
    serde_json::from_str(&text).map_err(|e| bad(format!("checkpoint.json: {e}")))
}

/// The checkpoint folder that `path` names: a run folder (its latest), a
/// `ckpt` folder (its latest), or a checkpoint folder itself.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, RlError> {
    let bad = |message: &str| RlError::Checkpoint { path: path.to_owned(), message: message.into() };
    for latest in [path.join("ckpt/latest"), path.join("latest")] {
        if latest.is_file() {
            let name = std::fs::read_to_string(&latest)?.trim().to_string();
            let dir = latest.parent().expect("has a parent").join(&name);
            if !dir.join("agent.json").is_file() {
                return Err(bad(&format!("'latest' names {name}, which is not a complete checkpoint")));
            }
            return Ok(dir);
        }
    }
    if path.join("agent.json").is_file() {
        return Ok(path.to_owned());
    }
    Err(bad("no checkpoint here: expected a run folder, its ckpt/ folder, or a step-… folder"))
}
