//! `sensitivity --captures`: what a capture set identifies together, and,
//! given candidates, which extra capture adds the most information at each
//! capture's measured noise floor ([`crate::align::design`]). Each capture is
//! differentiated in its own scene (2n + 2 renders at the parameters, its
//! `set` held), so a user knows which second micrograph to take.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::sensitivity::SensitivityOptions;
use super::twin::{mesh_or_paper_via, read_params, search_scene, write_pinned};
use crate::align::captures::{Capture, CaptureSet};
use crate::align::design::{analyse_set, rank, CaptureInformation, Ranked};
use crate::align::identify::Identifiability;
use crate::align::jacobian::FiniteDifferences;
use crate::align::search::View;
use crate::align::{Objective, Reward};
use crate::report::figure::GroupedBars;
use crate::twin::{self, Physical, Pin, Renderer, RendererOptions};

#[derive(Debug, Serialize)]
pub struct CaptureSensitivity {
    pub captures_file: PathBuf,
    pub candidates_file: Option<PathBuf>,
    pub reward: Reward,
    pub at: Physical,
    pub renders: usize,
    /// Each capture alone.
    pub alone: Vec<(String, Identifiability)>,
    /// The set together.
    pub set: Identifiability,
    /// Each candidate added to the set, the most informative first.
    pub candidates: Vec<Ranked>,
    pub figure: PathBuf,
    pub json: PathBuf,
}

/// The reward analysed: one (default regions), since the ranking is of one distance.
fn reward_of(opts: &SensitivityOptions) -> Result<Reward> {
    match opts.rewards.as_slice() {
        [] => Ok(super::DEFAULT_REWARD),
        [one] => Ok(*one),
        _ => bail!("--captures analyses one --reward: the captures are ranked by one distance"),
    }
}

pub fn capture_sensitivity(
    opts: &SensitivityOptions,
    captures: &Path,
    candidates: Option<&Path>,
) -> Result<CaptureSensitivity> {
    if !(opts.step > 0.0 && opts.step <= 0.25) {
        bail!("--step {} must be in (0, 0.25]: a fraction of each parameter's range", opts.step);
    }
    let reward = reward_of(opts)?;
    let set = CaptureSet::load(captures)?;
    let others = candidates.map(CaptureSet::load).transpose()?;
    let shared = set.spec.pinning(&opts.pins).with_context(|| format!("{}: --pin", set.file.display()))?;
    let names: Vec<String> = shared.parameters.iter().map(|p| p.name.clone()).collect();
    let mut at = match &opts.params {
        Some(p) => read_params(p, &set.spec)?,
        None => shared.defaults(),
    };
    at.extend(shared.pinned_values());
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let mut renders = 0;
    let mut information = |c: &Capture, group: &str| -> Result<(CaptureInformation, Identifiability)> {
        let (info, alone, made) = differentiate(opts, &blender, (c, group), reward, &names, &at)?;
        renders += made;
        Ok((info, alone))
    };
    let mut infos = Vec::new();
    let mut alone = Vec::new();
    for c in &set.captures {
        let (info, a) = information(c, "captures")?;
        infos.push(info);
        alone.push((c.name.clone(), a));
    }
    let mut extra = Vec::new();
    for c in others.iter().flat_map(|o| &o.captures) {
        extra.push(information(c, "candidates")?.0);
    }
    let in_set: Vec<&CaptureInformation> = infos.iter().collect();
    let together = analyse_set(&names, &in_set, opts.tolerance);
    let ranked = rank(&names, &in_set, &extra, opts.tolerance);
    let figure = opts.out.join("captures.png");
    draw(&figure, &names, (&together, &alone, &ranked), opts.tolerance)?;
    let json = opts.out.join("sensitivity.json");
    let report = CaptureSensitivity {
        captures_file: captures.to_owned(),
        candidates_file: candidates.map(Path::to_owned),
        reward,
        at,
        renders,
        alone,
        set: together,
        candidates: ranked,
        figure,
        json: json.clone(),
    };
    crate::io_util::write_json(&json, &report)?;
    Ok(report)
}

/// One capture differentiated in its own scene with its `set` (and the
/// pins) held: its information over the shared `names`, its own analysis,
/// and the renders made.
fn differentiate(
    opts: &SensitivityOptions,
    blender: &Path,
    (capture, group): (&Capture, &str),
    reward: Reward,
    names: &[String],
    at: &Physical,
) -> Result<(CaptureInformation, Identifiability, usize)> {
    let dir = opts.out.join(group).join(capture.folder());
    let held: Vec<Pin> = opts
        .pins
        .iter()
        .filter(|p| !capture.set.contains_key(&p.name))
        .cloned()
        .chain(capture.set.iter().map(|(name, &value)| Pin { name: name.clone(), value }))
        .collect();
    let spec = twin::SceneSpec::load(&capture.scene)?
        .pinning(&held)
        .with_context(|| format!("capture {:?}: its `set` and --pin", capture.name))?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let scene = write_pinned(&spec, &capture.scene, &dir)?;
    let scene = search_scene(&scene, &dir, opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(capture.mesh.as_deref(), &opts.out)?;
    let renderer = Renderer::start(
        &RendererOptions::new(blender, &scene, &mesh, &dir.join("renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let mask = reward.needs_mask().then(|| renderer.hole_mask()).transpose()?;
    let point = View::params_of(&capture.set, at);
    let fd = FiniteDifferences::around(&renderer, &point, opts.step, 0)?;
    let objective = Objective::new(reward, fd.base(), mask.clone(), renderer.size())?;
    let floor = objective.distance(fd.base_other_seed())?;
    let (_, jacobian) = fd.linearise(&objective)?;
    let free: Vec<String> = renderer.scene().parameters.iter().map(|p| p.name.clone()).collect();
    let alone = Identifiability::analyse(&free, &jacobian, floor, opts.tolerance);
    let info = CaptureInformation::new(&capture.name, names, &free, &jacobian, floor);
    Ok((info, alone, fd.renders() + usize::from(mask.is_some())))
}

/// Per parameter, the error no render resolves: the set, and the set with each candidate.
fn draw(
    path: &Path,
    names: &[String],
    (set, alone, ranked): (&Identifiability, &[(String, Identifiability)], &[Ranked]),
    tolerance: f64,
) -> Result<()> {
    let of = |a: &Identifiability| -> Vec<f64> {
        names
            .iter()
            .map(|n| a.parameters.iter().position(|p| p == n).map_or(f64::INFINITY, |i| a.resolvable[i]))
            .collect()
    };
    let mut series: Vec<(String, Vec<f64>)> =
        alone.iter().map(|(name, a)| (format!("{name} alone"), of(a))).collect();
    if alone.len() > 1 {
        series.push(("the set together".into(), set.resolvable.clone()));
    }
    series.extend(
        ranked
            .iter()
            .map(|r| (format!("+ {} (volume ÷ {:.3})", r.capture, r.gain.exp()), r.resolvable.clone())),
    );
    GroupedBars {
        title: "What the captures tell: the error no render resolves, per parameter".into(),
        y_label: "unresolvable error (fraction of the range, log)".into(),
        groups: names.to_vec(),
        series,
        threshold: Some((format!("identified: ≤ {:.0} %", 100.0 * tolerance), tolerance)),
        range: (1e-3, 2.0),
    }
    .write_png(path, (1300, 700))?;
    Ok(())
}

impl fmt::Display for CaptureSensitivity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let pct = |v: f64| if v.is_finite() { format!("{:.1}", 100.0 * v) } else { "—".into() };
        writeln!(
            f,
            "{} renders; unresolvable error per parameter under {} (% of its range; * not identified):",
            self.renders, self.reward
        )?;
        write!(f, "  {:<20}", "parameter")?;
        let mut columns: Vec<(String, Vec<f64>)> = Vec::new();
        for (name, a) in &self.alone {
            let values =
                self.set.parameters.iter().map(|p| {
                    a.parameters.iter().position(|q| q == p).map_or(f64::INFINITY, |i| a.resolvable[i])
                });
            columns.push((name.clone(), values.collect()));
        }
        columns.push(("together".into(), self.set.resolvable.clone()));
        columns.extend(self.candidates.iter().map(|r| (format!("+{}", r.capture), r.resolvable.clone())));
        for (name, _) in &columns {
            write!(f, " {:>12.12}", name)?;
        }
        writeln!(f)?;
        for (i, p) in self.set.parameters.iter().enumerate() {
            write!(f, "  {p:<20}")?;
            for (_, v) in &columns {
                let mark = if v[i] <= self.set.tolerance { ' ' } else { '*' };
                write!(f, " {:>11}{mark}", pct(v[i]))?;
            }
            writeln!(f)?;
        }
        writeln!(f, "together: {} of {} identified", self.set.identified().len(), self.set.parameters.len())?;
        for (k, r) in self.candidates.iter().enumerate() {
            writeln!(
                f,
                "  {}. + {}: shrinks what the set cannot tell apart {:.1} × in volume; {} identified",
                k + 1,
                r.capture,
                r.gain.exp(),
                r.identified.len()
            )?;
        }
        if let Some(best) = self.candidates.first() {
            writeln!(f, "take next: {}", best.capture)?;
        }
        write!(f, "wrote {}, {}", self.json.display(), self.figure.display())
    }
}
