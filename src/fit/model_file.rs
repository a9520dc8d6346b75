//! Writes a fitted model in the format of `rig-config/models/*.toml`, so
//! `run`, `sim` and `analyze` load it with the same loader, plus a `[fit]`
//! table of provenance: the source logs, the fit date, the method.

use std::fmt::Write as _;

use crate::model::{LocustModel, SERIES_NAMES};

/// Column units as in Table 2 and the built-in files.
const UNITS: [(&str, f64); 9] = [
    ("1e-3 N", 1e3),
    ("1e-3 N", 1e3),
    ("1e-6 N m", 1e6),
    ("1e-3 N/rad", 1e3),
    ("1e-3 N/rad", 1e3),
    ("1e-6 N m/rad", 1e6),
    ("1e-3 N/(m/s)", 1e3),
    ("1e-3 N/(m/s)", 1e3),
    ("1e-6 N m/(m/s)", 1e6),
];

/// What the `[fit]` table records.
pub struct FitProvenance<'a> {
    pub logs: &'a [String],
    /// ISO 8601, UTC.
    pub date: &'a str,
    pub notes: &'a [String],
}

fn quote(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// The model file's text. Coefficients are written with 9 significant
/// digits (far below their standard errors), phases in radians.
pub fn model_toml(model: &LocustModel, provenance: &FitProvenance<'_>) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Locust {}: linear periodic force model, eq (4.10) of the seed paper,\n\
         # identified by `tether fit` (seed section 4) from class-1 recordings.\n\
         # Each series is P(t) = c_0 + sum_n c_n sin(n w t + phi_n), w = 2 pi f;\n\
         # alpha columns per radian of (alpha - alpha_ref), U columns per m/s of\n\
         # (U - U_ref). Phases are aligned by a time shift so that Z's first\n\
         # harmonic has zero phase (section 4.3).\n",
        model.name
    );
    let _ = writeln!(out, "name = {}", quote(&model.name));
    let _ = writeln!(
        out,
        "source = {}\n",
        quote("tether fit: seed section 4 pipeline on the logs listed in [fit]")
    );
    let _ = writeln!(
        out,
        "[reference]\nalpha_ref_deg = {}\nU_ref_m_per_s = {}\ng_m_per_s2 = {}\n",
        model.alpha_ref.to_degrees(),
        model.speed_ref,
        model.gravity
    );
    let param = |p: &crate::model::Parameter| {
        let provenance = match p.provenance {
            crate::model::Provenance::Derived => "derived",
            crate::model::Provenance::Estimated => "estimated",
            crate::model::Provenance::Measured => "measured",
        };
        format!(
            "{{ value = {:e}, provenance = \"{provenance}\", method = {} }}",
            p.value,
            quote(&p.method)
        )
    };
    let _ = writeln!(
        out,
        "[body]\n# As entered by the user, who weighed the insect.\nmass_kg = {}\npitch_inertia_kg_m2 = {}\n",
        param(&model.mass),
        param(&model.pitch_inertia)
    );
    let _ = writeln!(
        out,
        "[wingbeat]\nfrequency_hz = {}\n",
        param(&model.wingbeat_frequency)
    );
    let _ = writeln!(
        out,
        "[extra_derivatives]\n# Not identified by a class-1 fit (seed section 6.1).\nX_q = {:e}\nZ_q = {:e}\nM_q = {:e}\n",
        model.extra.x_q, model.extra.z_q, model.extra.m_q
    );
    let _ = writeln!(out, "[fit]");
    let logs: Vec<String> = provenance.logs.iter().map(|l| quote(l)).collect();
    let _ = writeln!(out, "logs = [{}]", logs.join(", "));
    let _ = writeln!(out, "date = {}", quote(provenance.date));
    let _ = writeln!(
        out,
        "tool = {}",
        quote(&format!(
            "tether {} ({})",
            env!("CARGO_PKG_VERSION"),
            crate::log::GIT_REVISION
        ))
    );
    let notes: Vec<String> = provenance.notes.iter().map(|l| quote(l)).collect();
    let _ = writeln!(out, "notes = [\n  {},\n]\n", notes.join(",\n  "));
    let _ = writeln!(out, "[table2]");
    let columns: Vec<String> = SERIES_NAMES.iter().map(|s| quote(s)).collect();
    let _ = writeln!(out, "columns = [{}]", columns.join(", "));
    let units: Vec<String> = UNITS.iter().map(|(u, _)| quote(u)).collect();
    let _ = writeln!(out, "c_units = [{}]", units.join(", "));
    let _ = writeln!(out, "phi_unit = \"rad\"\nrows = [");
    for n in 0..=model.table.harmonics {
        let mut row = format!("  [{n}");
        for s in 0..9 {
            let c = model.table.c[s][n] * UNITS[s].1;
            let phi = if n == 0 {
                "nan".to_string()
            } else {
                format!("{:.9}", model.table.phi[s][n])
            };
            let _ = write!(row, ", {c:.9e}, {phi}");
        }
        let _ = writeln!(out, "{row}],");
    }
    let _ = writeln!(out, "]");
    out
}
