//! `tgv-twin serve-env`: the twin as one Gymnasium environment over JSON lines
//! on stdin and stdout, for Python (`python/tgv_twin_gym`, a `gymnasium.Env`).
//! Requests and replies, one JSON object per line:
//!
//! ```text
//! {"cmd": "spaces"}                 → {"ok": true, "obs_dim": N, "act_dim": M, "obs_low": 0, "obs_high": 1, "act_low": -1, "act_high": 1, "reward": "regions"}
//! {"cmd": "reset", "seed": S?}      → {"ok": true, "obs": [...], "info": {}}
//! {"cmd": "step", "action": [...]}  → {"ok": true, "obs": [...], "reward": r, "terminated": false, "truncated": b, "info": {...}}
//! {"cmd": "render"}                 → {"ok": true, "width": W, "height": H, "rgb": BASE64 of W·H·3 bytes}
//! {"cmd": "close"}                  → {"ok": true}, and the workers stop
//! ```
//! A bad request gets `{"ok": false, "error": …}` and the server goes on. An
//! episode starts at the scene's defaults and is truncated after
//! `--episode-length` steps; after a truncation, the next `step` starts the
//! next episode (Gymnasium's caller resets first).

use std::io::{BufRead, Write};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use base64::Engine;
use serde_json::{json, Value};

use crate::align::Reward;
use crate::rl::{TgvTwinEnv, TwinEnvOptions, VecEnv};
use crate::twin::{self, Backend, Renderer, RendererOptions, Timeouts};

#[derive(Debug, Clone)]
pub struct ServeEnvOptions {
    pub blender: Option<PathBuf>,
    pub backend: Backend,
    /// Default: the shipped scenes/tgv_array_8x6.json.
    pub scene: Option<PathBuf>,
    /// Default: the paper's via, written into `dir`.
    pub mesh: Option<PathBuf>,
    pub target: PathBuf,
    pub reward: Reward,
    pub mask: Option<PathBuf>,
    pub episode_length: usize,
    /// Render size (0 × 0: the scene's).
    pub resolution: (u32, u32),
    pub samples: Option<u32>,
    /// The workers' folder (renders, the paper's via).
    pub dir: PathBuf,
    pub timeouts: Timeouts,
}

/// What `render` shows: the last step's image, or the episode's first.
struct Frames {
    first: PathBuf,
    current: PathBuf,
}

pub fn serve_env(opts: &ServeEnvOptions) -> Result<()> {
    if opts.episode_length == 0 {
        bail!("--episode-length 0: an episode needs at least one step");
    }
    twin::load_rgb(&opts.target).context("reading the target micrograph")?;
    std::fs::create_dir_all(&opts.dir).with_context(|| format!("creating {}", opts.dir.display()))?;
    let mesh = super::twin::mesh_or_paper_via(opts.mesh.as_deref(), &opts.dir)?;
    let scene = opts.scene.clone().unwrap_or_else(twin::default_scene);
    let scene = super::twin::search_scene(&scene, &opts.dir, opts.resolution, opts.samples.unwrap_or(0))?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let renderer = Renderer::start(
        &RendererOptions::new(&blender, &scene, &mesh, &opts.dir.join("renders"))
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let objective =
        crate::align::Objective::for_renderer(&renderer, opts.reward, &opts.target, opts.mask.as_deref())?;
    let env_opts = TwinEnvOptions {
        n_envs: 1,
        episode_length: opts.episode_length,
        samples: opts.samples,
        ..TwinEnvOptions::default()
    };
    let mut env = TgvTwinEnv::new(renderer, objective, env_opts);
    let out_dir = env.renderer().out_dir().to_owned();
    let mut frames = Frames { first: out_dir.join("first.png"), current: out_dir.join("env0.png") };
    let mut stdout = std::io::stdout().lock();
    for line in std::io::stdin().lock().lines() {
        let line = line.context("reading stdin")?;
        if line.trim().is_empty() {
            continue;
        }
        let (reply, close) = match serde_json::from_str::<Value>(&line) {
            Ok(request) => {
                let close = request["cmd"] == "close";
                (
                    answer(&mut env, &mut frames, &request)
                        .unwrap_or_else(|e| json!({"ok": false, "error": format!("{e:#}")})),
                    close,
                )
            }
            Err(e) => (json!({"ok": false, "error": format!("not a JSON request: {e}")}), false),
        };
        writeln!(stdout, "{reply}")?;
        stdout.flush()?;
        if close {
            break;
        }
    }
    env.close();
    Ok(())
}

fn answer(env: &mut TgvTwinEnv, frames: &mut Frames, request: &Value) -> Result<Value> {
    match request["cmd"].as_str() {
        Some("spaces") => {
            let (obs, act) = (env.observation_space(), env.action_space());
            Ok(json!({
                "ok": true, "obs_dim": obs.shape(), "act_dim": act.shape(),
                "obs_low": obs.low[0], "obs_high": obs.high[0], "act_low": act.low[0], "act_high": act.high[0],
                "reward": env.objective().reward().to_string(),
            }))
        }
        Some("reset") => {
            let first_reset = !frames.first.exists();
            let obs = env.reset(request["seed"].as_u64())?.remove(0);
            if first_reset {
                std::fs::copy(&frames.current, &frames.first).context("keeping the episode's first frame")?;
            }
            frames.current = frames.first.clone();
            Ok(json!({"ok": true, "obs": obs, "info": {}}))
        }
        Some("step") => {
            let action: Vec<f32> = serde_json::from_value(request["action"].clone())
                .context("'action' must be an array of numbers")?;
            if action.len() != env.action_space().shape() || action.iter().any(|a| !a.is_finite()) {
                bail!("'action' must be {} finite numbers, got {:?}", env.action_space().shape(), action);
            }
            let step = env.step(&[action])?.remove(0);
            frames.current = env.renderer().out_dir().join("env0.png");
            // Gymnasium's step returns the episode's last observation; the
            // vectorised env already moved on to the next episode's first.
            let obs = step.final_obs.unwrap_or(step.obs);
            Ok(json!({
                "ok": true, "obs": obs, "reward": step.reward, "terminated": step.terminated,
                "truncated": step.truncated, "info": step.info,
            }))
        }
        Some("render") => {
            let image = twin::load_rgb(&frames.current)?;
            let rgb = base64::engine::general_purpose::STANDARD.encode(image.as_raw());
            Ok(json!({"ok": true, "width": image.width(), "height": image.height(), "rgb": rgb}))
        }
        Some("close") => Ok(json!({"ok": true})),
        _ => bail!("unknown command {} (known: spaces, reset, step, render, close)", request["cmd"]),
    }
}
