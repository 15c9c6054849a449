//! What `align` reports: `align.json` and the summary it prints.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::align::analysis::RewardAnalysis;
use crate::align::refine::Refinement;
use crate::align::search::SearchResult;
use crate::align::{Method, Recovery, Reward};
use crate::twin::{self, Physical};
#[derive(Debug, Serialize)]
pub struct AlignReport {
    pub target: PathBuf,
    /// The scene searched: the one given, or its copy in the output folder with the pins held.
    pub scene: PathBuf,
    /// The parameters held at known values (`--pin`), by name.
    pub pinned: Physical,
    pub mesh: PathBuf,
    pub method: Method,
    pub reward: Reward,
    pub budget: usize,
    pub renders: usize,
    /// Of them, renders of a stopped run replayed from `search/journal.jsonl` (not made again).
    pub resumed_renders: usize,
    pub search_resolution: (u32, u32),
    pub search_samples: u32,
    /// The reward's distance of the search's best to the target: the mean
    /// at the verification seeds when `verification` is not empty, else its
    /// one render's.
    pub best_distance: f64,
    /// The search's last new bests re-scored at [`crate::align::search::VERIFY_SEEDS`]
    /// (from a budget of 80), the chosen one the lowest mean.
    pub verification: Vec<crate::align::search::Verified>,
    /// At the scene's full size: the reward's distance and the paper's KL.
    /// None when a stop request came first.
    pub full_size_distance: Option<f64>,
    pub full_size_kl: Option<f64>,
    /// Whether the best render explains the micrograph (None: another aspect ratio).
    pub fit: Option<crate::align::Fit>,
    pub best_params: Physical,
    /// With `--target-params`: the errors against the parameters the target was made from.
    pub recovery: Option<AgainstTruth>,
    /// (renders so far, best distance so far).
    pub convergence: Vec<(usize, f64)>,
    /// With `--refine`: the search's best refined at the scene's full size;
    /// `best_params` are then the refinement's.
    pub refinement: Option<Refinement>,
    /// The analysis at the best point, when asked for: which of the
    /// parameters above the view cannot identify (at the refinement's
    /// setting when refined, else at the search's).
    pub identifiability: Option<RewardAnalysis>,
    /// With `--method policy`: where its first episode started.
    pub policy_start: Option<PolicyStarted>,
    pub blender_build: String,
    /// Cycles' device of the search (CPU and GPU renders differ slightly).
    pub device: twin::Device,
    pub seconds: f64,
    /// Whether a stop request (Ctrl-C, SIGTERM) ended it early: the best
    /// parameters are the best of the renders made, and the steps after
    /// the stop (refinement, analysis, the full-size render and its
    /// figures) were not made.
    pub interrupted: bool,
    pub files: Vec<PathBuf>,
}

/// `align --target-params`: how far the parameters found are from the ones
/// the target was rendered from, each as a fraction of its range.
#[derive(Debug, Serialize)]
pub struct AgainstTruth {
    pub target_params: PathBuf,
    pub truth: Physical,
    /// The search's best; over what the analysis identifies when it was made there (not refined).
    pub search: Recovery,
    /// With `--refine`: the refined best, over what the refinement's analysis identifies.
    pub refined: Option<Recovery>,
    /// The middle of every range, no search: what the errors are to be set beside.
    pub middle: Recovery,
}

impl AgainstTruth {
    /// The errors of the search's best and of the refined best against `truth`;
    /// each over what the analysis made at that point identifies.
    pub(super) fn of(
        target_params: &Path,
        truth: Physical,
        spec: &twin::SceneSpec,
        found: &SearchResult,
        refinement: Option<&Refinement>,
        identifiability: Option<&RewardAnalysis>,
    ) -> Result<Self, twin::ParamError> {
        let analysis = identifiability.map(|a| &a.analysis);
        // Refined, the analysis is the refinement's: it says nothing of the search's setting.
        let at_search = if refinement.is_none() { analysis } else { None };
        let search = Recovery::of(spec, &truth, &found.best_params, at_search)?;
        let refined = refinement.map(|r| Recovery::of(spec, &truth, &r.best_params, analysis)).transpose()?;
        let middle = Recovery::of_middle(spec, &truth)?;
        Ok(Self { target_params: target_params.to_owned(), truth, search, refined, middle })
    }

    /// The errors of `best_params` (the refined best where refined).
    pub fn best(&self) -> &Recovery {
        self.refined.as_ref().unwrap_or(&self.search)
    }
}

/// Where `--method policy`'s first episode started.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyStarted {
    /// The bank target of the policy's run it started at (None: the defaults).
    pub bank_target: Option<usize>,
    /// That target's render's distance to the micrograph (a render of the
    /// run's, not of this search).
    pub bank_distance: Option<f64>,
    /// Why the defaults where the nearest bank target was asked for.
    pub note: Option<String>,
    pub params: Physical,
}

impl PolicyStarted {
    /// At the defaults (their values set once the scene is known).
    #[cfg(feature = "rl")]
    pub(super) fn at_defaults(note: Option<String>) -> Self {
        Self { bank_target: None, bank_distance: None, note, params: Physical::default() }
    }

    /// Where the policy started, in one line; `d` names the distance.
    pub fn describe(&self, d: &str) -> String {
        match (self.bank_target, self.bank_distance, &self.note) {
            (Some(i), Some(distance), _) => format!(
                "the policy started at its bank's target {i}, the nearest to the micrograph ({d} \
                 {distance:.5} for the bank's render of it)"
            ),
            (_, _, Some(note)) => format!("the policy started at the scene's defaults: {note}"),
            _ => "the policy started at the scene's defaults".to_owned(),
        }
    }
}

impl AlignReport {
    /// The search's lines: its best, how it was chosen, where a policy
    /// started, the refinement and the full-size render.
    fn fmt_search(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.reward.distance_name();
        writeln!(
            f,
            "{} over {} renders: best {d} {:.5} at {}×{}",
            self.method.name(),
            self.renders,
            self.best_distance,
            self.search_resolution.0,
            self.search_resolution.1,
        )?;
        if let Some(chosen) = self.verification.iter().find(|v| v.mean == self.best_distance) {
            writeln!(
                f,
                "  (the mean of {} renders at other seeds: its search render scored {:.5}; \
                 {} new bests re-scored)",
                chosen.distances.len(),
                chosen.search_distance,
                self.verification.len()
            )?;
        }
        if let Some(s) = &self.policy_start {
            writeln!(f, "{}", s.describe(&d))?;
        }
        if self.resumed_renders > 0 {
            writeln!(
                f,
                "resumed: {} renders of the stopped search replayed from its journal",
                self.resumed_renders
            )?;
        }
        if self.interrupted {
            writeln!(
                f,
                "interrupted: the best of the renders made is kept; the steps after the stop were not made \
                 (the same command resumes a CMA-ES or random search)"
            )?;
        }
        if let Some(r) = &self.refinement {
            let how = match (r.converged, r.interrupted) {
                (true, _) => "converged",
                (_, true) => "interrupted",
                _ => "iterations used up",
            };
            writeln!(
                f,
                "refined at {}×{}, {} spp over {} renders ({} iterations, {how}): {} {:.5} → {:.5}",
                r.resolution.0,
                r.resolution.1,
                r.samples,
                r.renders,
                r.iterations.len(),
                self.reward.distance_name(),
                r.start_distance,
                r.best_distance
            )?;
        }
        if let (Some(distance), Some(kl)) = (self.full_size_distance, self.full_size_kl) {
            writeln!(
                f,
                "best at the scene's own size and samples: {} {distance:.5}, KL {kl:.5}",
                self.reward.distance_name(),
            )?;
        }
        if let Some(fit) = &self.fit {
            writeln!(f, "{}", fit.describe())?;
        }
        Ok(())
    }

    /// One line per parameter found, with its error against the truth where
    /// known and a note where the view does not identify it.
    fn fmt_parameters(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let unidentified: Vec<&str> = match &self.identifiability {
            Some(a) => {
                let a = &a.analysis;
                a.parameters
                    .iter()
                    .zip(&a.identifiable)
                    .filter(|(_, ok)| !**ok)
                    .map(|(p, _)| p.as_str())
                    .collect()
            }
            None => Vec::new(),
        };
        let best_errors = self.recovery.as_ref().map(AgainstTruth::best);
        for (name, value) in &self.best_params {
            let truth = best_errors.and_then(|r| r.parameters.iter().find(|p| &p.name == name));
            let truth = truth.map_or(String::new(), |p| {
                format!("  truth {:>9.4}, {:>5.1} % of its range off", p.truth, 100.0 * p.error)
            });
            let note =
                if unidentified.contains(&name.as_str()) { "  (not identified by this view)" } else { "" };
            writeln!(f, "  {name:<20} {value:>10.4}{truth}{note}")?;
        }
        if let Some(r) = &self.recovery {
            let refined = r.refined.as_ref().map(|x| ("refined best", x));
            for (what, e) in std::iter::once(("search's best", &r.search)).chain(refined) {
                writeln!(f, "  against the truth ({}), the {what}: {e}", r.target_params.display())?;
            }
            writeln!(
                f,
                "  the middle of every range, with no search, would be: mean error {:.1} %, worst {:.1} %",
                100.0 * r.middle.mean,
                100.0 * r.middle.worst
            )?;
        }
        Ok(())
    }
}

impl fmt::Display for AlignReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.fmt_search(f)?;
        self.fmt_parameters(f)?;
        if self.identifiability.is_none() {
            let why = if self.interrupted { "interrupted" } else { "--no-identify" };
            writeln!(f, "  (identifiability not analysed: {why})")?;
        } else {
            // Measured: from 30 % away, scenes 10–25 % off on "identified" parameters scored as the truth;
            // and at a truth, the others made up for 5 % moves of three of its four "identified" sides.
            writeln!(
                f,
                "  (the analysis is local and linear: what the view resolves around this point, not that the \
                 search reached the truth, and a curved valley can make up for a move it calls resolvable: \
                 `sensitivity --params best_params.json --profile-budget N` checks; docs/notebook, \"Profiles\")"
            )?;
        }
        writeln!(f, "  ({})", crate::align::captures::MeasuredPrediction::ONE_VIEW.line())?;
        write!(
            f,
            "wrote {}",
            self.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}
