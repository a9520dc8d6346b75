//! The seed's §4 pipeline from recordings to a locust model: per-recording
//! Fourier fits (§4.2), phase alignment (§4.3), the zeroth-coefficient
//! correction (§4.4), the reference model (§4.5), the linear periodic
//! model with its outlier conditions (§4.6), and the verification by r²
//! and quasi-static equilibrium (§4.7, §4.8). Pure computation: the
//! recordings come in as vectors, the model goes out as a struct.

use super::fourier::{FourierFit, Polar, fit_fourier_multi, to_polar};
use super::ols::{OlsFit, ols, two_sided_p};
use super::phase::{PhaseError, PhaseVector, phase_vector};
use crate::model::{
    Equilibrium, EquilibriumError, ExtraDerivatives, LocustModel, MAX_HARMONICS, Parameter,
    Provenance, SeriesTable, forward_flight,
};

/// Components in the order X, Z, M.
pub const COMPONENTS: [&str; 3] = ["X", "Z", "M"];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// An angle-series recording at a perturbed body angle.
    Angle,
    /// The reference recording made right after an angle recording.
    Reference,
    /// A speed-series recording (no paired reference).
    Speed,
}

/// One recorded condition: body-axis forces at the CoM, SI.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    pub label: String,
    pub kind: Kind,
    /// Body angle to the flow, rad.
    pub alpha: f64,
    /// Tunnel speed, m/s.
    pub speed: f64,
    pub sample_rate: f64,
    /// Where it came from (log and segment), for reports.
    pub source: String,
    /// X, Z (N) and M (N m).
    pub forces: [Vec<f64>; 3],
    /// For an angle recording: the index of its paired reference.
    pub paired_reference: Option<usize>,
}

#[derive(Clone, Debug)]
pub struct FitOptions {
    /// The first fit's harmonics (the seed's h = 10), for the count of
    /// significant harmonics.
    pub initial_harmonics: usize,
    /// The fit carried forward (the seed's h = 8).
    pub harmonics: usize,
    /// Points per cycle of the §4.6 reconstructions (the seed's 500).
    pub points_per_cycle: usize,
    pub alpha_ref: f64,
    pub speed_ref: f64,
    pub gravity: f64,
    /// Significance level of coefficients (the seed's 0.05).
    pub significance: f64,
    /// Family-wise level of the outlier test.
    pub outlier_level: f64,
    /// Refit the linear periodic model without the outlier conditions.
    pub drop_outliers: bool,
    /// Apply §4.4 (off only to measure what it does).
    pub correct_zeroth: bool,
    pub mass: Parameter,
    pub pitch_inertia: Parameter,
    pub name: String,
}

impl FitOptions {
    /// The seed's choices, with the body parameters the user weighed.
    pub fn seed(name: &str, mass: f64, pitch_inertia: f64) -> Self {
        let measured = |method: &str, value| Parameter {
            value,
            provenance: Provenance::Measured,
            method: method.to_string(),
        };
        Self {
            initial_harmonics: 10,
            harmonics: 8,
            points_per_cycle: 500,
            alpha_ref: 7f64.to_radians(),
            speed_ref: 3.5,
            gravity: 9.8066,
            significance: 0.05,
            outlier_level: 0.05,
            drop_outliers: false,
            correct_zeroth: true,
            mass: measured("weighed; entered as tether fit --mass-kg", mass),
            pitch_inertia: measured(
                "measured; entered as tether fit --pitch-inertia-kg-m2",
                pitch_inertia,
            ),
            name: name.to_string(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("recording {index} ({source_name}): {cause}")]
    Phase {
        index: usize,
        source_name: String,
        cause: PhaseError,
    },
    #[error("recording {index} ({source_name}): the Fourier fit is singular ({beats} beats)")]
    Singular {
        index: usize,
        source_name: String,
        beats: usize,
    },
    #[error("no {what} recordings: {hint}")]
    Missing {
        what: &'static str,
        hint: &'static str,
    },
    #[error(
        "the {series} series' linear periodic model is singular: its conditions need at least two distinct {variable} values"
    )]
    Degenerate {
        series: &'static str,
        variable: &'static str,
    },
    #[error("options: {0}")]
    Options(String),
}

/// What §4.2–4.4 made of one recording.
#[derive(Clone, Debug)]
pub struct RecordingFit {
    pub phase: PhaseVector,
    /// h = `initial_harmonics`, per component.
    pub initial: Vec<FourierFit>,
    /// h = `harmonics`, per component.
    pub fit: Vec<FourierFit>,
    /// Significant harmonics of the initial fit, per component.
    pub significant: [usize; 3],
    /// The §4.3 shift (rad): Z's first-harmonic phase, removed as a time
    /// shift `φ_n → φ_n − n·shift` from every component.
    pub shift: f64,
    /// The aligned series (eq 4.3 form), c_0 as fitted.
    pub aligned: Vec<Polar>,
    /// c_0 after §4.4 (equal to the fitted c_0 where none applies).
    pub corrected_c0: [f64; 3],
    pub frequency: f64,
}

impl RecordingFit {
    /// The aligned phase vector: `Φ + shift`, in [0, 2π).
    pub fn aligned_phase(&self, i: usize) -> f64 {
        (self.phase.phase[i] + self.shift).rem_euclid(2.0 * std::f64::consts::PI)
    }
}

/// The §4.6 fit of eq (4.4) or (4.5): per component, coefficients
/// `[a_{ref,0}, a_{ref,1}, b_{ref,1}, …, a_{d,0}, a_{d,1}, b_{d,1}, …]`.
#[derive(Clone, Debug)]
pub struct PeriodicFit {
    pub fits: Vec<OlsFit>,
    /// Recordings (indices) whose conditions went in.
    pub conditions: Vec<usize>,
    pub harmonics: usize,
}

impl PeriodicFit {
    fn block(&self, component: usize, derivative: bool) -> (Vec<f64>, Vec<f64>) {
        let p = 1 + 2 * self.harmonics;
        let off = if derivative { p } else { 0 };
        let f = &self.fits[component];
        (
            f.coefficients[off..off + p].to_vec(),
            (off..off + p).map(|i| f.p_value(i)).collect(),
        )
    }

    /// A series in eq (4.3) form and, per harmonic, whether it is
    /// significant (either of a_n, b_n at `level`; for n = 0, a_0).
    pub fn series(&self, component: usize, derivative: bool, level: f64) -> (Polar, Vec<bool>) {
        let (coef, p) = self.block(component, derivative);
        let mut c = vec![coef[0]];
        let mut phi = vec![0.0];
        let mut significant = vec![p[0] < level];
        for n in 1..=self.harmonics {
            let (cn, pn) = to_polar(coef[2 * n - 1], coef[2 * n]);
            c.push(cn);
            phi.push(pn);
            significant.push(p[2 * n - 1] < level || p[2 * n] < level);
        }
        (Polar { c, phi }, significant)
    }

    /// Standard error of c_n of a series, from those of a_n and b_n.
    pub fn amplitude_se(&self, component: usize, derivative: bool, n: usize) -> f64 {
        let p = 1 + 2 * self.harmonics;
        let off = if derivative { p } else { 0 };
        let f = &self.fits[component];
        if n == 0 {
            return f.standard_errors[off];
        }
        let (a, b) = (f.coefficients[off + 2 * n - 1], f.coefficients[off + 2 * n]);
        let (sa, sb) = (
            f.standard_errors[off + 2 * n - 1],
            f.standard_errors[off + 2 * n],
        );
        let c = a.hypot(b);
        if c == 0.0 {
            sa.max(sb)
        } else {
            ((a * sa).powi(2) + (b * sb).powi(2)).sqrt() / c
        }
    }
}

/// A condition whose mean force the linear model does not explain.
#[derive(Clone, Debug, PartialEq)]
pub struct Outlier {
    pub recording: usize,
    pub component: usize,
    /// Externally studentised residual of the condition mean.
    pub t: f64,
    /// Two-sided p-value, Bonferroni-corrected over conditions × X, Z, M.
    pub p_corrected: f64,
}

/// The studentised residual of every condition mean of a series.
#[derive(Clone, Debug, PartialEq)]
pub struct OutlierScan {
    pub series: &'static str,
    /// `(recording, component, t, corrected p)` for every condition.
    pub residuals: Vec<Outlier>,
    pub level: f64,
}

impl OutlierScan {
    pub fn outliers(&self) -> Vec<&Outlier> {
        self.residuals
            .iter()
            .filter(|o| o.p_corrected < self.level)
            .collect()
    }
}

#[derive(Debug)]
pub struct SeriesFit {
    pub options: FitOptions,
    pub recordings: Vec<RecordingFit>,
    /// The §4.5 reference model per component (aligned, concatenated).
    pub reference_model: Vec<FourierFit>,
    /// Mean c_0 of the references, per component.
    pub reference_c0: [f64; 3],
    pub angle: PeriodicFit,
    pub speed: PeriodicFit,
    pub angle_outliers: OutlierScan,
    pub speed_outliers: OutlierScan,
    /// Recordings left out of the final fit.
    pub dropped: Vec<usize>,
    pub model: LocustModel,
    /// Significance of every harmonic of the nine series (Table 2 bold).
    pub significant: [Vec<bool>; 9],
    /// Standard errors of every c_n of the nine series.
    pub amplitude_se: [Vec<f64>; 9],
    /// r² against the full model and the zeroth harmonics only, X, Z, M.
    pub r_squared: [(f64, f64); 3],
    pub r_squared_points: usize,
    pub equilibrium: Result<Equilibrium, EquilibriumError>,
}

/// Progress of a long fit: `(stage, done, total)`.
pub type Progress<'a> = &'a mut dyn FnMut(&str, usize, usize);

/// §4.2–4.3 for one recording.
pub fn fit_recording(
    index: usize,
    recording: &Recording,
    options: &FitOptions,
) -> Result<RecordingFit, FitError> {
    let phase = phase_vector(&recording.forces[1], recording.sample_rate).map_err(|cause| {
        FitError::Phase {
            index,
            source_name: recording.source.clone(),
            cause,
        }
    })?;
    let (s, e) = (phase.start(), phase.end());
    let responses: Vec<&[f64]> = recording.forces.iter().map(|f| &f[s..e]).collect();
    let singular = || FitError::Singular {
        index,
        source_name: recording.source.clone(),
        beats: phase.beats(),
    };
    let mut fits = fit_fourier_multi(
        &phase.phase,
        &responses,
        &[options.initial_harmonics, options.harmonics],
    )
    .ok_or_else(singular)?;
    let fit = fits.pop().ok_or_else(singular)?;
    let initial = fits.pop().ok_or_else(singular)?;
    let significant = [0, 1, 2].map(|c| initial[c].significant_harmonics(options.significance));
    let polar: Vec<Polar> = fit.iter().map(FourierFit::polar).collect();
    let shift = polar[1].phi.get(1).copied().unwrap_or(0.0);
    let aligned: Vec<Polar> = polar.iter().map(|p| p.shifted(shift)).collect();
    let corrected_c0 = [0, 1, 2].map(|c| aligned[c].c[0]);
    Ok(RecordingFit {
        frequency: phase.mean_frequency(recording.sample_rate),
        phase,
        initial,
        fit,
        significant,
        shift,
        aligned,
        corrected_c0,
    })
}

/// §4.2–4.3 for every recording, on as many threads as the machine has
/// cores (the recordings are independent); this thread reports progress.
fn fit_recordings(
    recordings: &[Recording],
    options: &FitOptions,
    progress: Progress<'_>,
) -> Result<Vec<RecordingFit>, FitError> {
    let total = recordings.len();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, 8)
        .min(total.max(1));
    let mut results: Vec<Option<Result<RecordingFit, FitError>>> =
        (0..total).map(|_| None).collect();
    std::thread::scope(|scope| {
        let workers: Vec<_> = (1..threads)
            .map(|t| {
                scope.spawn(move || {
                    (t..total)
                        .step_by(threads)
                        .map(|i| (i, fit_recording(i, &recordings[i], options)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for (done, i) in (0..total).step_by(threads).enumerate() {
            progress("Fourier fits (§4.2)", done * threads, total);
            results[i] = Some(fit_recording(i, &recordings[i], options));
        }
        for w in workers {
            // Workers only compute, and errors are values; a worker that
            // did panic leaves its recordings unfitted, reported below.
            if let Ok(part) = w.join() {
                for (i, r) in part {
                    results[i] = Some(r);
                }
            }
        }
    });
    progress("Fourier fits (§4.2)", total, total);
    results
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            r.unwrap_or_else(|| {
                Err(FitError::Singular {
                    index: i,
                    source_name: recordings[i].source.clone(),
                    beats: 0,
                })
            })
        })
        .collect()
}

fn validate(options: &FitOptions) -> Result<(), FitError> {
    let bad = |s: String| Err(FitError::Options(s));
    if options.harmonics == 0
        || options.harmonics > MAX_HARMONICS
        || options.initial_harmonics < options.harmonics
    {
        return bad(format!(
            "harmonics must satisfy 1 <= h ({}) <= initial h ({}) and h <= {MAX_HARMONICS}",
            options.harmonics, options.initial_harmonics
        ));
    }
    if options.points_per_cycle < 4 * options.harmonics + 2 {
        return bad(format!(
            "{} points per cycle cannot resolve {} harmonics",
            options.points_per_cycle, options.harmonics
        ));
    }
    for (what, v) in [
        ("mass", options.mass.value),
        ("pitch inertia", options.pitch_inertia.value),
        ("gravity", options.gravity),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return bad(format!("{what} must be positive and finite, found {v}"));
        }
    }
    Ok(())
}

/// The whole §4 pipeline over an angle series (angle and reference
/// recordings) and a speed series.
pub fn fit_series(
    recordings: &[Recording],
    options: &FitOptions,
    progress: Progress<'_>,
) -> Result<SeriesFit, FitError> {
    validate(options)?;
    let of_kind = |k: Kind| -> Vec<usize> {
        (0..recordings.len())
            .filter(|&i| recordings[i].kind == k)
            .collect()
    };
    let (angles, references, speeds) = (
        of_kind(Kind::Angle),
        of_kind(Kind::Reference),
        of_kind(Kind::Speed),
    );
    if angles.is_empty() || references.is_empty() {
        return Err(FitError::Missing {
            what: "angle-series",
            hint: "the angle series (its angle and reference recordings) is needed",
        });
    }
    if speeds.is_empty() {
        return Err(FitError::Missing {
            what: "speed-series",
            hint: "the speed series is needed for X_U, Z_U and M_U",
        });
    }
    let mut fits = fit_recordings(recordings, options, progress)?;

    // §4.4: the paired reference's c_0 out, the references' mean c_0 in.
    let reference_c0 = [0, 1, 2].map(|c| {
        references
            .iter()
            .map(|&r| fits[r].aligned[c].c[0])
            .sum::<f64>()
            / references.len() as f64
    });
    if options.correct_zeroth {
        for &a in &angles {
            if let Some(r) = recordings[a].paired_reference {
                let paired = fits[r].aligned.iter().map(|p| p.c[0]).collect::<Vec<_>>();
                for c in 0..3 {
                    fits[a].corrected_c0[c] = fits[a].aligned[c].c[0] - paired[c] + reference_c0[c];
                }
            }
        }
    }

    // §4.5: the references, aligned and concatenated, as one series.
    let mut phases = Vec::new();
    let mut values: [Vec<f64>; 3] = Default::default();
    for &r in &references {
        let f = &fits[r];
        for i in 0..f.phase.phase.len() {
            phases.push(f.aligned_phase(i));
        }
        for c in 0..3 {
            values[c].extend_from_slice(&recordings[r].forces[c][f.phase.start()..f.phase.end()]);
        }
    }
    let responses: Vec<&[f64]> = values.iter().map(|v| v.as_slice()).collect();
    let reference_model = fit_fourier_multi(&phases, &responses, &[options.harmonics])
        .and_then(|mut v| v.pop())
        .ok_or(FitError::Singular {
            index: references[0],
            source_name: "the concatenated references".into(),
            beats: 0,
        })?;

    // §4.6 with the outlier scan; refit without outliers if asked.
    progress("linear periodic model (§4.6)", 0, 1);
    let condition = |i: usize| -> f64 {
        match recordings[i].kind {
            Kind::Speed => recordings[i].speed - options.speed_ref,
            _ => recordings[i].alpha - options.alpha_ref,
        }
    };
    let angle_outliers = scan_outliers("angle", &angles, &fits, &condition, options.outlier_level);
    let speed_outliers = scan_outliers("speed", &speeds, &fits, &condition, options.outlier_level);
    let mut dropped = Vec::new();
    if options.drop_outliers {
        for scan in [&angle_outliers, &speed_outliers] {
            for o in scan.outliers() {
                if !dropped.contains(&o.recording) {
                    dropped.push(o.recording);
                }
            }
        }
    }
    let keep = |set: &[usize]| -> Vec<usize> {
        set.iter()
            .copied()
            .filter(|i| !dropped.contains(i))
            .collect()
    };
    let angle = periodic_fit(
        "angle",
        "body angle",
        &keep(&angles),
        &fits,
        &condition,
        options,
    )?;
    let speed = periodic_fit("speed", "speed", &keep(&speeds), &fits, &condition, options)?;
    progress("linear periodic model (§4.6)", 1, 1);

    // The model: reference terms from the angle series (as the seed).
    let h = options.harmonics;
    let mut table = SeriesTable {
        harmonics: h,
        c: [[0.0; MAX_HARMONICS + 1]; 9],
        phi: [[0.0; MAX_HARMONICS + 1]; 9],
    };
    let mut significant: [Vec<bool>; 9] = Default::default();
    let mut amplitude_se: [Vec<f64>; 9] = Default::default();
    for (s, (fit, component, derivative)) in [
        (&angle, 0, false),
        (&angle, 1, false),
        (&angle, 2, false),
        (&angle, 0, true),
        (&angle, 1, true),
        (&angle, 2, true),
        (&speed, 0, true),
        (&speed, 1, true),
        (&speed, 2, true),
    ]
    .into_iter()
    .enumerate()
    {
        let (polar, sig) = fit.series(component, derivative, options.significance);
        for n in 0..=h {
            table.c[s][n] = polar.c[n];
            // phi_0 is unused; the loader leaves it 0.
            table.phi[s][n] = if n == 0 { 0.0 } else { polar.phi[n] };
        }
        significant[s] = sig;
        amplitude_se[s] = (0..=h)
            .map(|n| fit.amplitude_se(component, derivative, n))
            .collect();
    }
    let frequency = references
        .iter()
        .map(|&r| fits[r].phase.beats() as f64)
        .sum::<f64>()
        / references
            .iter()
            .map(|&r| {
                (fits[r].phase.end() - fits[r].phase.start()) as f64 / recordings[r].sample_rate
            })
            .sum::<f64>();
    let model = LocustModel {
        name: options.name.clone(),
        source: None,
        alpha_ref: options.alpha_ref,
        speed_ref: options.speed_ref,
        gravity: options.gravity,
        mass: options.mass.clone(),
        pitch_inertia: options.pitch_inertia.clone(),
        wingbeat_frequency: Parameter {
            value: frequency,
            provenance: Provenance::Measured,
            method:
                "mean wing-beat frequency of the reference recordings (beats / time, seed §4.6)"
                    .into(),
        },
        extra: ExtraDerivatives::default(),
        table,
    };

    progress("verification (§4.7)", 0, 1);
    let (r_squared, r_squared_points) = verification_r2(
        recordings,
        &fits,
        &model,
        &reference_c0,
        options.correct_zeroth,
    );
    progress("verification (§4.7)", 1, 1);
    let equilibrium = forward_flight(&model);
    Ok(SeriesFit {
        options: options.clone(),
        recordings: fits,
        reference_model,
        reference_c0,
        angle,
        speed,
        angle_outliers,
        speed_outliers,
        dropped,
        model,
        significant,
        amplitude_se,
        r_squared,
        r_squared_points,
        equilibrium,
    })
}

/// Eq (4.4)/(4.5) on `points_per_cycle` reconstructed points per
/// condition: the condition's aligned series with its corrected c_0.
fn periodic_fit(
    series: &'static str,
    variable: &'static str,
    conditions: &[usize],
    fits: &[RecordingFit],
    condition: &dyn Fn(usize) -> f64,
    options: &FitOptions,
) -> Result<PeriodicFit, FitError> {
    let h = options.harmonics;
    let points = options.points_per_cycle;
    let p = 2 * (1 + 2 * h);
    let mut data: [Vec<f64>; 3] = Default::default();
    let mut offsets = Vec::new();
    let mut phases = Vec::new();
    for &i in conditions {
        let f = &fits[i];
        for j in 0..points {
            let phase = 2.0 * std::f64::consts::PI * j as f64 / points as f64;
            for c in 0..3 {
                let mut polar = f.aligned[c].clone();
                polar.c[0] = f.corrected_c0[c];
                data[c].push(polar.value(phase));
            }
            offsets.push(condition(i));
            phases.push(phase);
        }
    }
    let responses: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
    let fits = ols(phases.len(), p, &responses, |i, row| {
        let half = 1 + 2 * h;
        row[0] = 1.0;
        for n in 1..=h {
            let (s, c) = (n as f64 * phases[i]).sin_cos();
            row[2 * n - 1] = c;
            row[2 * n] = s;
        }
        for k in 0..half {
            row[half + k] = offsets[i] * row[k];
        }
    })
    .ok_or(FitError::Degenerate { series, variable })?;
    Ok(PeriodicFit {
        fits,
        conditions: conditions.to_vec(),
        harmonics: h,
    })
}

/// Externally studentised residuals of the condition means (corrected
/// c_0) about their straight line in the condition variable. Under the
/// linear model each is Student t on n − 3 degrees of freedom; the
/// p-values are Bonferroni-corrected over the conditions and X, Z, M.
fn scan_outliers(
    series: &'static str,
    conditions: &[usize],
    fits: &[RecordingFit],
    condition: &dyn Fn(usize) -> f64,
    level: f64,
) -> OutlierScan {
    let n = conditions.len();
    let mut residuals = Vec::new();
    if n >= 4 {
        let x: Vec<f64> = conditions.iter().map(|&i| condition(i)).collect();
        let mean_x = x.iter().sum::<f64>() / n as f64;
        let sxx: f64 = x.iter().map(|v| (v - mean_x).powi(2)).sum();
        for c in 0..3 {
            let y: Vec<f64> = conditions
                .iter()
                .map(|&i| fits[i].corrected_c0[c])
                .collect();
            if sxx == 0.0 {
                continue;
            }
            let mean_y = y.iter().sum::<f64>() / n as f64;
            let slope = x.iter().zip(&y).map(|(a, b)| (a - mean_x) * b).sum::<f64>() / sxx;
            let e: Vec<f64> = x
                .iter()
                .zip(&y)
                .map(|(a, b)| b - mean_y - slope * (a - mean_x))
                .collect();
            let rss: f64 = e.iter().map(|v| v * v).sum();
            let dof = n - 2;
            for k in 0..n {
                let leverage = 1.0 / n as f64 + (x[k] - mean_x).powi(2) / sxx;
                // Residual variance without condition k (the "external" s).
                let rss_without = rss - e[k] * e[k] / (1.0 - leverage);
                let s2 = rss_without.max(0.0) / (dof - 1) as f64;
                let t = e[k] / (s2 * (1.0 - leverage)).sqrt();
                let p = two_sided_p(t, dof - 1);
                residuals.push(Outlier {
                    recording: conditions[k],
                    component: c,
                    t,
                    p_corrected: (p * (3 * n) as f64).min(1.0),
                });
            }
        }
    }
    OutlierScan {
        series,
        residuals,
        level,
    }
}

/// §4.7: r² of observed against predicted instantaneous force over every
/// recording, for the full model and its zeroth harmonics; angle-series
/// observations corrected as in §4.4.
fn verification_r2(
    recordings: &[Recording],
    fits: &[RecordingFit],
    model: &LocustModel,
    reference_c0: &[f64; 3],
    correct: bool,
) -> ([(f64, f64); 3], usize) {
    let h = model.table.harmonics;
    let mut sums = [[Moments::default(); 2]; 3];
    let mut points = 0;
    let mut cos = vec![0.0; h + 1];
    let mut sin = vec![0.0; h + 1];
    for (r, f) in recordings.iter().zip(fits) {
        let correction: [f64; 3] = match (correct, r.kind, r.paired_reference) {
            (true, Kind::Angle, Some(p)) => {
                [0, 1, 2].map(|c| fits[p].aligned[c].c[0] - reference_c0[c])
            }
            _ => [0.0; 3],
        };
        // Eq (4.10) at this recording's (alpha, U): one series a component,
        // as (c sin φ, c cos φ) pairs.
        let (da, du) = (r.alpha - model.alpha_ref, r.speed - model.speed_ref);
        let combined: [Vec<(f64, f64)>; 3] = [0, 1, 2].map(|c| {
            (0..=h)
                .map(|n| {
                    let term = |s: usize| {
                        if n == 0 {
                            (model.table.c[s][0], 0.0)
                        } else {
                            super::fourier::from_polar(model.table.c[s][n], model.table.phi[s][n])
                        }
                    };
                    let (r0, a0, u0) = (term(c), term(c + 3), term(c + 6));
                    (r0.0 + da * a0.0 + du * u0.0, r0.1 + da * a0.1 + du * u0.1)
                })
                .collect()
        });
        for i in 0..f.phase.phase.len() {
            super::fourier::harmonics_at(f.aligned_phase(i), &mut cos, &mut sin, h);
            for c in 0..3 {
                let k = &combined[c];
                let mut predicted = k[0].0;
                for n in 1..=h {
                    predicted += k[n].0 * cos[n] + k[n].1 * sin[n];
                }
                let observed = r.forces[c][f.phase.start() + i] - correction[c];
                sums[c][0].add(observed, predicted);
                sums[c][1].add(observed, k[0].0);
            }
        }
        points += f.phase.phase.len();
    }
    (
        [0, 1, 2].map(|c| (sums[c][0].r_squared(), sums[c][1].r_squared())),
        points,
    )
}

/// Co-moments for r² over millions of points, summed about fixed shifts
/// (the first pair seen) so the sums do not cancel: no division a point.
#[derive(Clone, Copy, Default)]
struct Moments {
    n: f64,
    shift: Option<(f64, f64)>,
    sx: f64,
    sy: f64,
    sxx: f64,
    syy: f64,
    sxy: f64,
}

impl Moments {
    fn add(&mut self, x: f64, y: f64) {
        let (kx, ky) = *self.shift.get_or_insert((x, y));
        let (dx, dy) = (x - kx, y - ky);
        self.n += 1.0;
        self.sx += dx;
        self.sy += dy;
        self.sxx += dx * dx;
        self.syy += dy * dy;
        self.sxy += dx * dy;
    }
    fn r_squared(&self) -> f64 {
        let vxx = self.sxx - self.sx * self.sx / self.n;
        let vyy = self.syy - self.sy * self.sy / self.n;
        let vxy = self.sxy - self.sx * self.sy / self.n;
        if vxx <= 0.0
            || vyy <= 1e-12 * self.syy.max(f64::MIN_POSITIVE)
            || vxx.is_nan()
            || vyy.is_nan()
        {
            // A constant prediction explains nothing.
            0.0
        } else {
            vxy * vxy / (vxx * vyy)
        }
    }
}
