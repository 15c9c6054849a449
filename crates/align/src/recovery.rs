//! How far found parameters are from a known truth, each as a fraction of its
//! range: what `align --target-params`, `run`'s report and the recovery bench
//! measure. Over the parameters an identifiability analysis identifies where
//! one was made, since an error the view cannot see is not the search's to fix
//! (issue 13's targets: ≤ 5 % mean, ≤ 10 % worst, and the identifiable
//! combinations of the others within 5 %).

use serde::Serialize;

use super::identify::Identifiability;
use tgv_render::{ParamError, Physical, SceneSpec};

/// One parameter's error.
#[derive(Debug, Clone, Serialize)]
pub struct ParameterError {
    pub name: String,
    pub truth: f64,
    pub found: f64,
    /// |found − truth| / (max − min).
    pub error: f64,
    /// Whether the analysis identifies it (absent: no analysis).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub identified: Option<bool>,
}

/// The error of an unidentified parameter's best-determined combination with
/// its partner (see [`super::identify::Combination`]).
#[derive(Debug, Clone, Serialize)]
pub struct CombinationError {
    /// As "0.71·sun_energy + 0.70·sun_angle", parameters in fractions of their ranges.
    pub formula: String,
    /// |found − truth| of the combination, in fractions of the ranges.
    pub error: f64,
    /// Whether the analysis resolves the combination within its tolerance.
    pub identifiable: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Recovery {
    /// Over every parameter of the scene.
    pub mean: f64,
    pub worst: f64,
    /// Over the parameters the analysis identifies; absent without an
    /// analysis or where it identifies none (no mean over nothing that could
    /// read as a target met).
    pub mean_identified: Option<f64>,
    pub worst_identified: Option<f64>,
    /// The worst error of the combinations the analysis resolves.
    pub worst_combination: Option<f64>,
    /// In the scene's order: the free parameters, which the means are over.
    pub parameters: Vec<ParameterError>,
    /// The parameters held at known values (`--pin`): their pin against the truth.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pinned: Vec<ParameterError>,
    pub combinations: Vec<CombinationError>,
}

impl Recovery {
    /// The errors of `found` against `truth` in `spec`'s ranges, over what
    /// `analysis` (made with `spec`'s parameters) identifies where given.
    pub fn of(
        spec: &SceneSpec,
        truth: &Physical,
        found: &Physical,
        analysis: Option<&Identifiability>,
    ) -> Result<Self, ParamError> {
        // A pin need not be the truth: that error is the user's, reported apart.
        let free = |p: &Physical| -> Physical {
            p.iter()
                .filter(|(n, _)| !spec.pinned.iter().any(|q| &q.name == *n))
                .map(|(n, v)| (n.clone(), *v))
                .collect()
        };
        let (t, f) =
            (spec.fractions_from_physical(&free(truth))?, spec.fractions_from_physical(&free(found))?);
        let pinned = spec
            .pinned
            .iter()
            .map(|p| {
                let truth = truth.get(&p.name).copied().unwrap_or(p.default);
                let error = (p.default - truth).abs() / (p.max - p.min);
                ParameterError { name: p.name.clone(), truth, found: p.default, error, identified: None }
            })
            .collect();
        let identified = |name: &str| {
            analysis.map(|a| a.parameters.iter().position(|p| p == name).is_some_and(|i| a.identifiable[i]))
        };
        let parameters: Vec<ParameterError> = spec
            .parameters
            .iter()
            .zip(t.iter().zip(&f))
            .map(|(p, (ut, uf))| ParameterError {
                name: p.name.clone(),
                truth: truth.get(&p.name).copied().unwrap_or(p.default),
                found: found.get(&p.name).copied().unwrap_or(p.default),
                error: (uf - ut).abs(),
                identified: identified(&p.name),
            })
            .collect();
        let fraction = |u: &[f64], name: &str| {
            spec.parameters.iter().position(|p| p.name == name).map_or(f64::NAN, |i| u[i])
        };
        let combinations: Vec<CombinationError> = analysis
            .map(|a| a.combinations.as_slice())
            .unwrap_or_default()
            .iter()
            .map(|c| CombinationError {
                formula: c.formula(),
                error: (c.value(|n| fraction(&f, n)) - c.value(|n| fraction(&t, n))).abs(),
                identifiable: c.identifiable,
            })
            .collect();
        let (mean, worst) = mean_and_worst(parameters.iter().map(|p| p.error)).unwrap_or((0.0, 0.0));
        let seen = mean_and_worst(parameters.iter().filter(|p| p.identified == Some(true)).map(|p| p.error));
        let worst_combination =
            mean_and_worst(combinations.iter().filter(|c| c.identifiable).map(|c| c.error)).map(|m| m.1);
        Ok(Self {
            mean,
            worst,
            mean_identified: seen.map(|m| m.0),
            worst_identified: seen.map(|m| m.1),
            worst_combination,
            parameters,
            pinned,
            combinations,
        })
    }

    /// The errors of the middle of every free range: what an alignment that
    /// learned nothing from its images scores (a fifth of the ranges, on
    /// average, for a truth drawn from the middle 80 %). A search's errors
    /// mean something only below it.
    pub fn of_middle(spec: &SceneSpec, truth: &Physical) -> Result<Self, ParamError> {
        Self::of(spec, truth, &spec.middle(), None)
    }

    /// The parameter with the largest error.
    pub fn worst_parameter(&self) -> Option<&ParameterError> {
        self.parameters.iter().max_by(|a, b| a.error.total_cmp(&b.error))
    }
}

/// "mean 19.8 % of the ranges, worst 36.2 % (glass_transmission); …".
impl std::fmt::Display for Recovery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pc = |v: f64| 100.0 * v;
        write!(f, "mean error {:.1} % of the ranges, worst {:.1} %", pc(self.mean), pc(self.worst))?;
        if let Some(p) = self.worst_parameter() {
            write!(f, " ({})", p.name)?;
        }
        let analysed = self.parameters.iter().any(|p| p.identified.is_some());
        match (self.mean_identified, self.worst_identified) {
            (Some(mean), Some(worst)) => {
                let n = self.parameters.iter().filter(|p| p.identified == Some(true)).count();
                write!(f, "; over the {n} identified: mean {:.1} %, worst {:.1} %", pc(mean), pc(worst))?;
            }
            _ if analysed => write!(f, "; the view identifies none of them here")?,
            _ => {}
        }
        if let Some(worst) = self.worst_combination {
            write!(f, "; identified combinations: worst {:.1} %", pc(worst))?;
        }
        if let Some((_, worst)) = mean_and_worst(self.pinned.iter().map(|p| p.error)) {
            let n = self.pinned.len();
            write!(f, "; {n} pinned, not counted (up to {:.1} % off the truth)", pc(worst))?;
        }
        Ok(())
    }
}

/// (mean, maximum) of `values`; None where there are none.
fn mean_and_worst(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let v: Vec<f64> = values.collect();
    (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64, v.iter().copied().fold(0.0, f64::max)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> SceneSpec {
        SceneSpec::load(&tgv_render::default_scene()).unwrap()
    }

    #[test]
    fn errors_are_fractions_of_each_range_and_the_worst_is_named() {
        let spec = spec();
        let truth = spec.defaults();
        let mut found = truth.clone();
        // sun_angle spans 0–45°: 9° off is 20 % of it.
        *found.get_mut("sun_angle").unwrap() += 9.0;
        let r = Recovery::of(&spec, &truth, &found, None).unwrap();
        assert!((r.worst - 0.2).abs() < 1e-12 && (r.mean - 0.2 / spec.parameters.len() as f64).abs() < 1e-12);
        assert_eq!(r.worst_parameter().unwrap().name, "sun_angle");
        assert_eq!((r.mean_identified, r.worst_combination), (None, None));
        assert!(r.parameters.iter().all(|p| p.identified.is_none()));
        assert_eq!(r.to_string(), "mean error 2.0 % of the ranges, worst 20.0 % (sun_angle)");
    }

    #[test]
    fn pinned_parameters_are_reported_apart_from_the_free_ones() {
        let mut spec = spec();
        let mut truth = spec.defaults();
        *truth.get_mut("glass_ior").unwrap() = 1.45;
        // Pinned 0.02 off a truth of range 0.2: 10 % off, not in the means.
        spec.pin("glass_ior", 1.47).unwrap();
        let mut found = spec.defaults();
        *found.get_mut("sun_angle").unwrap() += 9.0;
        let r = Recovery::of(&spec, &truth, &found, None).unwrap();
        assert_eq!(r.parameters.len(), 9);
        assert!((r.worst - 0.2).abs() < 1e-12 && (r.mean - 0.2 / 9.0).abs() < 1e-12);
        assert_eq!(r.pinned.len(), 1);
        assert!((r.pinned[0].error - 0.1).abs() < 1e-9 && r.pinned[0].found == 1.47);
        assert!(r.to_string().ends_with("; 1 pinned, not counted (up to 10.0 % off the truth)"), "{r}");
    }

    #[test]
    fn over_the_identified_only_where_an_analysis_identifies_some() {
        let spec = spec();
        let names: Vec<String> = spec.parameters.iter().map(|p| p.name.clone()).collect();
        let n = names.len();
        // J sees the first parameter strongly, the others barely: only it is identified.
        let mut jacobian = ndarray::Array2::<f64>::from_elem((2 * n, n), 0.0);
        jacobian[[0, 0]] = 1e3;
        for i in 1..n {
            jacobian[[i, i]] = 1e-3;
        }
        let analysis = Identifiability::analyse(&names, &jacobian, 1.0, 0.05);
        assert_eq!(analysis.identified(), vec![names[0].as_str()]);
        let truth = spec.defaults();
        let mut found = truth.clone();
        let range = |i: usize| spec.parameters[i].max - spec.parameters[i].min;
        *found.get_mut(&names[0]).unwrap() += 0.03 * range(0);
        *found.get_mut(&names[1]).unwrap() += 0.4 * range(1);
        let r = Recovery::of(&spec, &truth, &found, Some(&analysis)).unwrap();
        assert!((r.mean_identified.unwrap() - 0.03).abs() < 1e-9, "{:?}", r.mean_identified);
        assert!((r.worst - 0.4).abs() < 1e-9);
        assert_eq!(r.parameters[0].identified, Some(true));
        assert_eq!(r.parameters[1].identified, Some(false));
        assert!(r.to_string().ends_with("; over the 1 identified: mean 3.0 %, worst 3.0 %"), "{r}");
        // Where the analysis identifies none, it says so rather than give a mean over nothing.
        let none = Identifiability::analyse(&names, &(jacobian * 1e-9), 1.0, 0.05);
        let r = Recovery::of(&spec, &truth, &found, Some(&none)).unwrap();
        assert_eq!(r.mean_identified, None);
        assert!(r.to_string().ends_with("; the view identifies none of them here"), "{r}");
    }
}
