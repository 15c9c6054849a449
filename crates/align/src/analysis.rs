//! What a view identifies, around a point: the finite-difference renders,
//! each reward's identifiability analysis of them, and each identified
//! parameter's profile (held off while Levenberg–Marquardt moves the others).
//! `tgv-twin sensitivity` and `align`'s analysis at its best both use it.

use serde::Serialize;

use super::identify::Identifiability;
use super::jacobian::FiniteDifferences;
use super::refine::{refine, Limits};
use super::search::View;
use super::{AlignError, Objective, Reward};
use tgv_render::{load_rgb, Physical, RenderJob, Renderer, TwinError};

/// The finite-difference step, as a fraction of each range (`--step`).
pub const STEP: f64 = 0.05;

#[derive(Debug, Serialize)]
pub struct RewardAnalysis {
    pub reward: Reward,
    #[serde(flatten)]
    pub analysis: Identifiability,
    /// With `--profile-budget`: each parameter the linear analysis
    /// identifies, held `tolerance` off on either side ([`profile`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub profiles: Vec<Profile>,
}

impl RewardAnalysis {
    /// The parameters the linear analysis identifies and no profile made up
    /// for (all it identifies when there are no profiles).
    pub fn identified_on_profiles(&self) -> Vec<&str> {
        let compensated = |name: &str| self.profiles.iter().any(|p| p.parameter == name && !p.told_apart);
        self.analysis.identified().into_iter().filter(|n| !compensated(n)).collect()
    }
}

/// One side of a parameter's profile: the parameter held `offset` (a
/// fraction of its range) off the point while Levenberg–Marquardt moves the
/// others to make up for it, against the point's own render. The linear
/// analysis is local: along a curved valley the others can make up for a
/// move it calls resolvable (the diary, "Profiles").
#[derive(Debug, Clone, Serialize)]
pub struct Profile {
    pub parameter: String,
    pub offset: f64,
    pub renders: usize,
    /// The mean distance at the verification seeds to the point's render:
    /// of the point itself (other seeds: the floor), and of the held point
    /// after the others moved.
    pub at_point: f64,
    pub compensated: f64,
    /// (compensated − at_point) / the analysis's noise floor: the linear
    /// analysis counts a move resolvable where this exceeds 1.
    pub excess: f64,
    /// excess > 1: LM found no scene that makes up for the move within its
    /// budget (not a proof that none exists; false is one found).
    pub told_apart: bool,
    /// The other parameters' moves (fractions of their ranges), largest first.
    pub moves: Vec<(String, f64)>,
    /// The held point after the others moved.
    pub params: Physical,
}

/// The finite-difference renders around `at` and each reward's analysis of
/// them (with `mask` where a reward needs one); also the renders made.
pub fn analyse_at(
    renderer: &Renderer,
    at: &Physical,
    rewards: &[Reward],
    mask: Option<&image::GrayImage>,
    step: f64,
    tolerance: f64,
) -> Result<(Vec<RewardAnalysis>, usize), AlignError> {
    let fd = FiniteDifferences::around(renderer, at, step, 0)?;
    let names: Vec<String> = renderer.scene().parameters.iter().map(|p| p.name.clone()).collect();
    let mut analyses = Vec::new();
    for &reward in rewards {
        let objective = Objective::new(reward, fd.base(), mask.cloned(), renderer.size())?;
        let floor = objective.distance(fd.base_other_seed())?;
        let (_, jacobian) = fd.linearise(&objective)?;
        let analysis = Identifiability::analyse(&names, &jacobian, floor, tolerance);
        analyses.push(RewardAnalysis { reward, analysis, profiles: Vec::new() });
    }
    Ok((analyses, fd.renders()))
}

/// Profiles each parameter that `analysis` identifies at `at`: held
/// ±`tolerance` off (a side outside the range is skipped), the others
/// refined by Levenberg–Marquardt within `budget` renders against `at`'s
/// render at seed 0, the result re-scored at the verification seeds. The
/// parameter is told apart on a side when the distance stays more than the
/// noise floor above the point's own, as the linear analysis's ellipsoid
/// says; `told_apart` false there means a curved valley the linearisation
/// did not see. Returns the profiles and the renders made.
pub fn profile(
    renderer: &Renderer,
    at: &Physical,
    analysis: &RewardAnalysis,
    mask: Option<&image::GrayImage>,
    budget: usize,
    step: f64,
) -> Result<(Vec<Profile>, usize), AlignError> {
    let spec = renderer.scene();
    let a = &analysis.analysis;
    let point = renderer.render(vec![RenderJob::new(at.clone(), "profile-target.png", 0)])?.remove(0);
    let objective = Objective::new(analysis.reward, &load_rgb(&point.path)?, mask.cloned(), renderer.size())?;
    let at_point = super::search::distance_at(&[View::only(renderer, &objective)], at)?;
    let mut renders = 1 + super::search::VERIFY_SEEDS.len();
    let u = spec.fractions_from_physical(at)?;
    let mut profiles = Vec::new();
    for name in a.identified() {
        let i = a.parameters.iter().position(|p| p == name).expect("an analysed parameter");
        for offset in [-a.tolerance, a.tolerance] {
            if !(0.0..=1.0).contains(&(u[i] + offset)) {
                continue;
            }
            let mut held = u.clone();
            held[i] += offset;
            let start = spec.physical_from_fractions(&held)?;
            let limits = Limits::renders(budget, step).holding(i);
            let refined = refine(renderer, &objective, &start, limits)?;
            if refined.interrupted {
                return Err(TwinError::Interrupted.into());
            }
            let compensated =
                super::search::distance_at(&[View::only(renderer, &objective)], &refined.best_params)?;
            renders += refined.renders + super::search::VERIFY_SEEDS.len();
            let found = spec.fractions_from_physical(&refined.best_params)?;
            let mut moves: Vec<(String, f64)> = a
                .parameters
                .iter()
                .zip(found.iter().zip(&u))
                .filter(|(p, _)| *p != name)
                .map(|(p, (f, u))| (p.clone(), f - u))
                .collect();
            moves.sort_by(|x, y| y.1.abs().total_cmp(&x.1.abs()));
            let excess = (compensated - at_point) / a.noise_floor;
            tracing::info!(parameter = name, offset, excess, renders = refined.renders, "profile side");
            profiles.push(Profile {
                parameter: name.to_string(),
                offset,
                renders: refined.renders,
                at_point,
                compensated,
                excess,
                told_apart: excess > 1.0,
                moves,
                params: refined.best_params,
            });
        }
    }
    Ok((profiles, renders))
}
