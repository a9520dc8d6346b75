//! `tether plot LOG`: a run's states against time since each trial's
//! release (as the seed's Figs 8–12), and the measured forces against time
//! and against wing-beat phase (as Figs 2–7).

use std::path::Path;

use anyhow::Result;

use crate::cli::PlotArgs;
use crate::log::schema as pb;
use crate::log::{LogContents, read_log, topics};
use crate::model::Envelope;
use crate::plot::{Curve, Line, LineColour, LineStyle, Panel, panels, ramp_of, time_histories};

/// Every `n`th point is plenty for a 1000-pixel-wide figure.
/// A log's file name, for a title (its folder is in the figure's own path).
fn file_name(log: &Path) -> std::borrow::Cow<'_, str> {
    log.file_name()
        .map_or_else(|| log.to_string_lossy(), |n| n.to_string_lossy())
}

fn stride(len: usize, points: usize) -> usize {
    (len / points.max(1)).max(1)
}

/// One trial's times since release, body states, and (time, alpha in
/// degrees) and (time, U) points.
type TrialPoints = (Vec<f64>, Vec<[f64; 4]>, [Vec<(f64, f64)>; 2]);

/// The states of every trial against time since its release, with the
/// flow angle and speed against the free-flight envelope's limits (the
/// variables a trial ends on); `false`, drawing nothing, for a log with no
/// states (class 1 and 2 runs).
pub fn state_figure(log: &Path, png: &Path) -> Result<bool> {
    let contents = read_log(log)?.salvaging();
    let drawn = draw_states(&contents, log, png)?;
    super::report_salvage(&contents, "the figure")?;
    Ok(drawn)
}

/// Which of a panel's two limits to draw beside its values: a limit no
/// farther from the values' range than that range is wide (so the values
/// fill at least a third of the axis); with no values, both.
fn limits_in_view(values: impl Iterator<Item = f64>, limits: [f64; 2]) -> [bool; 2] {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return [true; 2];
    }
    let span = hi - lo;
    limits.map(|limit| (lo - limit).max(limit - hi) <= span)
}

fn draw_states(contents: &LogContents, log: &Path, png: &Path) -> Result<bool> {
    let states: Vec<pb::State> = contents.decode_all(topics::STATE)?;
    if states.is_empty() {
        return Ok(false);
    }
    // A rig's state is logged at the end of each sample's step; `tether
    // sim`'s (no sample rate) at its output times since release.
    let step_s = contents
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse::<f64>().ok())
        .map_or(0.0, |rate| 1.0 / rate);
    let mut trials: Vec<TrialPoints> = Vec::new();
    let mut first_time = Vec::new();
    let step = stride(states.len(), 20_000);
    for s in states.iter().step_by(step) {
        let trial = s.trial as usize;
        while trials.len() <= trial {
            trials.push(Default::default());
            first_time.push(None);
        }
        let t0 = *first_time[trial].get_or_insert(s.time_s - step_s);
        let t = s.time_s - t0;
        let (times, body, flow) = &mut trials[trial];
        times.push(t);
        body.push([s.u_m_per_s, s.w_m_per_s, s.q_rad_per_s, s.theta_rad]);
        flow[0].push((t, s.alpha_rad.to_degrees()));
        flow[1].push((t, s.speed_m_per_s));
    }
    let labels: Vec<String> = (1..=trials.len()).map(|i| format!("trial {i}")).collect();
    let n = trials.len();
    let flown: Vec<usize> = (0..n).filter(|&i| !trials[i].0.is_empty()).collect();
    let colour = |i: usize| {
        if n <= 10 {
            LineColour::Group(i)
        } else {
            ramp_of(i, n)
        }
    };
    let curves: Vec<Curve<'_>> = flown
        .iter()
        .map(|&i| Curve {
            label: &labels[i],
            times: &trials[i].0,
            states: &trials[i].1,
            colour: colour(i),
            style: LineStyle::Solid,
        })
        .collect();
    // The envelope's limits across the longest trial.
    let end = trials
        .iter()
        .filter_map(|t| t.0.last().copied())
        .fold(0.0f64, f64::max);
    let envelope = Envelope::free_flight();
    let limit = |v: f64| vec![(0.0, v), (end, v)];
    let limits = [
        [
            limit(envelope.alpha_min.to_degrees()),
            limit(envelope.alpha_max.to_degrees()),
        ],
        [limit(envelope.speed_min), limit(envelope.speed_max)],
    ];
    // A limit far from what was flown would squash the traces into a
    // line (U between 2.0 and 5.5 m/s, flown within 0.1 of 2.93): such a
    // limit is named in the axis's label instead of drawn.
    let in_view: Vec<[bool; 2]> = (0..2)
        .map(|k| {
            let flown_values = flown
                .iter()
                .flat_map(|&i| trials[i].2[k].iter().map(|p| p.1));
            limits_in_view(flown_values, [limits[k][0][0].1, limits[k][1][0].1])
        })
        .collect();
    let y_labels: Vec<String> = [("alpha", "deg"), ("U", "m/s")]
        .iter()
        .enumerate()
        .map(|(k, (name, unit))| {
            let off: Vec<String> = (0..2)
                .filter(|&j| !in_view[k][j])
                .map(|j| format!("{:.1}", limits[k][j][0].1))
                .collect();
            if off.is_empty() {
                format!("{name} ({unit})")
            } else {
                format!("{name} ({unit}; limit {} off scale)", off.join(", "))
            }
        })
        .collect();
    let more: Vec<Panel<'_>> = (0..2)
        .map(|k| {
            let y_label = y_labels[k].as_str();
            let mut lines: Vec<Line<'_>> = flown
                .iter()
                .map(|&i| Line {
                    label: &labels[i],
                    points: &trials[i].2[k],
                    colour: colour(i),
                    style: LineStyle::Solid,
                })
                .collect();
            for (j, points) in limits[k].iter().enumerate() {
                if !in_view[k][j] {
                    continue;
                }
                lines.push(Line {
                    label: "envelope limit",
                    points,
                    colour: LineColour::Reference,
                    style: LineStyle::Dashed,
                });
            }
            Panel {
                y_label,
                lines,
                legend: k == 0,
                y_range: None,
            }
        })
        .collect();
    let from_sim = step_s == 0.0;
    time_histories(
        png,
        &format!(
            "{} {}: {} body states by trial; a trial ends where alpha or U leaves the free-flight envelope (dashed)",
            if from_sim { "tether sim" } else { "tether run" },
            file_name(log),
            if from_sim {
                "simulated"
            } else {
                "closed-loop (class 3)"
            }
        ),
        &curves,
        more,
    )?;
    Ok(true)
}

/// A class 1 or 2 run's flow against run time: the angle and speed the
/// platform was commanded to, and what the insect got; with the flight
/// detector's verdict. `false` if the log has no commands.
pub fn flow_figure(log: &Path, png: &Path) -> Result<bool> {
    let contents = read_log(log)?;
    let commands: Vec<pb::PlatformCommand> = contents.decode_all(topics::COMMAND)?;
    if commands.is_empty() {
        return Ok(false);
    }
    let feedback: Vec<pb::PlatformFeedback> = contents.decode_all(topics::FEEDBACK)?;
    let flight: Vec<pb::Flight> = contents.decode_all(topics::FLIGHT)?;
    let rate: f64 = contents
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse().ok())
        .unwrap_or(10_000.0);
    let time = |sample: u64| sample as f64 / rate;
    let step = stride(commands.len(), 20_000);
    let commanded = [
        commands
            .iter()
            .step_by(step)
            .map(|c| (time(c.sample), c.pitch_rad.to_degrees()))
            .collect::<Vec<_>>(),
        commands
            .iter()
            .step_by(step)
            .map(|c| (time(c.sample), c.tunnel_m_per_s))
            .collect(),
    ];
    let step = stride(feedback.len(), 20_000);
    let achieved = [
        feedback
            .iter()
            .step_by(step)
            .map(|f| (time(f.sample), f.achieved_alpha_rad.to_degrees()))
            .collect::<Vec<_>>(),
        feedback
            .iter()
            .step_by(step)
            .map(|f| (time(f.sample), f.achieved_speed_m_per_s))
            .collect(),
    ];
    let step = stride(flight.len(), 20_000);
    let flying: Vec<(f64, f64)> = flight
        .iter()
        .step_by(step)
        .map(|f| (time(f.sample), if f.flying { 1.0 } else { 0.0 }))
        .collect();
    let mut stacked: Vec<Panel<'_>> = [("alpha (deg)", 0), ("U (m/s)", 1)]
        .into_iter()
        .map(|(y_label, k)| Panel {
            y_label,
            lines: vec![
                Line {
                    label: "commanded",
                    points: &commanded[k],
                    colour: LineColour::Group(2),
                    style: LineStyle::Solid,
                },
                Line {
                    label: "achieved",
                    points: &achieved[k],
                    colour: LineColour::Group(3),
                    style: LineStyle::Dashed,
                },
            ],
            legend: k == 0,
            y_range: None,
        })
        .collect();
    stacked.push(Panel {
        y_label: "flying (1 yes, 0 no)",
        lines: vec![Line {
            label: "flight detector",
            points: &flying,
            colour: LineColour::Group(1),
            style: LineStyle::Solid,
        }],
        legend: true,
        // A flag: its two values, whether or not both occur.
        y_range: Some((-0.1, 1.1)),
    });
    let class = match contents.attachment("protocol.toml") {
        Some(_) => "class 1 protocol",
        None => "class 2 playback",
    };
    panels(
        png,
        &format!(
            "tether run {}: {class}, the flow the platform set and the flight detector",
            file_name(log)
        ),
        "time (s)",
        &stacked,
    )?;
    Ok(true)
}

/// The samples a log recorded for analysis, as [first, one past last)
/// spans: a class 1 log's complete segments, a class 3 log's trials;
/// `None` for a log with neither (a class 2 playback).
fn recorded_spans(events: &[pb::Event]) -> Option<Vec<(u64, u64)>> {
    use pb::event::Kind;
    let mut spans = Vec::new();
    let mut open = None;
    for e in events {
        let kind = Kind::try_from(e.kind).unwrap_or(Kind::Unspecified);
        let word = crate::control::SegmentMark::word_of(&e.text);
        match (kind, word) {
            (Kind::Segment, Some("start")) | (Kind::TrialStart, _) => open = Some(e.sample),
            (Kind::Segment, Some("end")) | (Kind::TrialEnd, _) => {
                if let Some(from) = open.take() {
                    spans.push((from, e.sample));
                }
            }
            // A segment lost, or an attempt that flight interrupted.
            (Kind::Segment, _) => open = None,
            _ => {}
        }
    }
    (!spans.is_empty()).then_some(spans)
}

/// At most `columns` pairs of points, each the least and the greatest of
/// its share of `items`, in time order: a decimated trace that keeps its
/// peaks (every n-th sample would alias a wing beat into a sawtooth).
fn envelope_points<T>(
    items: &[T],
    columns: usize,
    point: impl Fn(&T) -> (f64, f64),
) -> Vec<(f64, f64)> {
    let per = items.len().div_ceil(columns.max(1)).max(1);
    if per <= 2 {
        return items.iter().map(&point).collect();
    }
    let mut out = Vec::with_capacity(2 * columns);
    for share in items.chunks(per) {
        let points: Vec<(f64, f64)> = share.iter().map(&point).collect();
        let least = points.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1));
        let greatest = points.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1));
        if let (Some(a), Some(b)) = (least, greatest) {
            let (first, second) = if a.0 <= b.0 { (a, b) } else { (b, a) };
            out.push(first);
            out.push(second);
        }
    }
    out
}

/// The measured wrench against run time, and against the true wing-beat
/// phase where the simulated rig logged it; `false` if the log has no
/// phase (or, from `tether sim`, no forces at all).
fn draw_forces(contents: &LogContents, by_time: &Path, by_phase: &Path) -> Result<bool> {
    let wrench: Vec<pb::Wrench> = contents.decode_all(topics::WRENCH)?;
    if wrench.is_empty() {
        return Ok(false);
    }
    let truth: Vec<pb::Truth> = contents.decode_all(topics::TRUTH)?;
    let rate: f64 = contents
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse().ok())
        .unwrap_or(10_000.0);
    let series = |pick: fn(&pb::Wrench) -> f64, scale: f64| -> Vec<(f64, f64)> {
        envelope_points(&wrench, 10_000, |w| {
            (w.sample as f64 / rate, pick(w) * scale)
        })
    };
    three_panels(
        by_time,
        "measured force at the centre of mass, body axes",
        "time (s)",
        [
            &series(|w| w.x_n, 1e3),
            &series(|w| w.z_n, 1e3),
            &series(|w| w.m_n_m, 1e6),
        ],
        LineStyle::Trace,
    )?;
    if truth.is_empty() {
        return Ok(false);
    }
    // Against phase: the seed plots one wing beat, 0..2 pi.
    let phase_of: std::collections::HashMap<u64, f64> = truth
        .iter()
        .map(|t| {
            (
                t.sample,
                t.wingbeat_phase_rad.rem_euclid(std::f64::consts::TAU),
            )
        })
        .collect();
    // Only samples of flight: not at rest (by the flight detector), and not
    // in a payload calibration (which ends with its result's event).
    let flight: Vec<pb::Flight> = contents.decode_all(topics::FLIGHT)?;
    let resting: std::collections::HashSet<u64> = flight
        .iter()
        .filter(|f| !f.flying)
        .map(|f| f.sample)
        .collect();
    let events: Vec<pb::Event> = contents.decode_all(topics::EVENTS)?;
    let calibrated_at = events
        .iter()
        .find(|e| e.text.starts_with("payload calibrat"))
        .map_or(0, |e| e.sample);
    // Within what was recorded: a class 1 log's complete segments, a
    // class 3 log's trials. The detector's hold-off after the insect
    // stops lets a few resting samples through its flag; these lie
    // outside.
    let spans = recorded_spans(&events);
    let recorded = |sample: u64| {
        spans
            .as_ref()
            .is_none_or(|spans| spans.iter().any(|&(from, to)| (from..to).contains(&sample)))
    };
    let in_flight: Vec<&pb::Wrench> = wrench
        .iter()
        .filter(|w| w.sample > calibrated_at && !resting.contains(&w.sample) && recorded(w.sample))
        .collect();
    if in_flight.is_empty() {
        println!(
            "no sample was taken in flight{}: the force against phase is not drawn",
            if spans.is_some() {
                " inside a segment or trial"
            } else {
                ""
            }
        );
        return Ok(false);
    }
    let step = stride(in_flight.len(), 30_000);
    let by = |pick: fn(&pb::Wrench) -> f64, scale: f64| -> Vec<(f64, f64)> {
        in_flight
            .iter()
            .step_by(step)
            .filter_map(|w| phase_of.get(&w.sample).map(|p| (*p, pick(w) * scale)))
            .collect()
    };
    three_panels(
        by_phase,
        "measured force against wing-beat phase (the simulated rig's true phase), samples in flight",
        "wing-beat phase (rad)",
        [
            &by(|w| w.x_n, 1e3),
            &by(|w| w.z_n, 1e3),
            &by(|w| w.m_n_m, 1e6),
        ],
        LineStyle::Dots,
    )?;
    Ok(true)
}

/// X, Z and M, a panel each.
fn three_panels(
    path: &Path,
    title: &str,
    x_label: &str,
    xzm: [&[(f64, f64)]; 3],
    style: LineStyle,
) -> Result<()> {
    let stacked: Vec<Panel<'_>> = ["X (mN)", "Z (mN)", "M (µN m)"]
        .into_iter()
        .zip(xzm)
        .map(|(y_label, points)| Panel {
            y_label,
            legend: false,
            lines: vec![Line {
                label: "measured",
                points,
                colour: LineColour::Group(2),
                style,
            }],
            y_range: None,
        })
        .collect();
    panels(path, title, x_label, &stacked)?;
    Ok(())
}

pub fn run(args: PlotArgs) -> Result<()> {
    let stem = args
        .log
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    let dir = args.out_dir.clone().unwrap_or_else(|| {
        args.log
            .parent()
            .map_or_else(|| Path::new(".").to_owned(), Path::to_owned)
    });
    std::fs::create_dir_all(&dir)?;
    let states = dir.join(format!("{stem}-states.png"));
    let flow = dir.join(format!("{stem}-flow.png"));
    let contents = read_log(&args.log)?.salvaging();
    if draw_states(&contents, &args.log, &states)? {
        println!("wrote {}", states.display());
    } else if flow_figure(&args.log, &flow)? {
        println!("wrote {}", flow.display());
    }
    let by_time = dir.join(format!("{stem}-forces.png"));
    let by_phase = dir.join(format!("{stem}-forces-phase.png"));
    draw_forces(&contents, &by_time, &by_phase)?;
    for path in [by_time, by_phase] {
        if path.exists() {
            println!("wrote {}", path.display());
        }
    }
    super::report_salvage(&contents, "the figures")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(sample: u64, kind: pb::event::Kind, text: &str) -> pb::Event {
        pb::Event {
            sample,
            kind: kind as i32,
            text: text.into(),
            ..pb::Event::default()
        }
    }

    /// The run figure's U panel: flown within 2.85..2.95 m/s, the
    /// envelope's 2.0 and 5.5 m/s are off the scale; a flight that reached
    /// 2.1 m/s shows the lower limit, 0.1 beyond a span of 0.85.
    #[test]
    fn a_limit_is_drawn_only_near_what_was_flown() {
        let near = [2.95, 2.9, 2.85];
        assert_eq!(limits_in_view(near.into_iter(), [2.0, 5.5]), [false, false]);
        let down = [2.95, 2.5, 2.1];
        assert_eq!(limits_in_view(down.into_iter(), [2.0, 5.5]), [true, false]);
        // A limit inside the values (a trial that crossed it) is drawn.
        assert_eq!(
            limits_in_view([1.0, 3.0].into_iter(), [2.0, 9.0]),
            [true, false]
        );
        assert_eq!(limits_in_view(std::iter::empty(), [2.0, 5.5]), [true, true]);
    }

    #[test]
    fn only_complete_segments_and_trials_are_recorded_spans() {
        use pb::event::Kind;
        let class1 = [
            event(100, Kind::Segment, "segment 0 start: angle 0"),
            event(200, Kind::Segment, "segment 0 end"),
            event(300, Kind::Segment, "segment 1 start: reference"),
            event(350, Kind::Segment, "segment 1 interrupted: flight stopped"),
            event(400, Kind::Segment, "segment 1 start: reference"),
            event(500, Kind::Segment, "segment 1 end"),
            event(600, Kind::Segment, "segment 2 lost: the run ended first"),
        ];
        assert_eq!(recorded_spans(&class1), Some(vec![(100, 200), (400, 500)]));
        let class3 = [
            event(10, Kind::TrialStart, "trial 1"),
            event(40, Kind::TrialEnd, "trial 1: envelope exit"),
            event(45, Kind::Phase, "resting"),
            event(70, Kind::TrialStart, "trial 2"),
            event(90, Kind::TrialEnd, "trial 2: time limit"),
        ];
        assert_eq!(recorded_spans(&class3), Some(vec![(10, 40), (70, 90)]));
        assert_eq!(recorded_spans(&[event(5, Kind::Note, "playback")]), None);
    }

    /// A 20 Hz wing beat at 10 kHz, 5 s of it, in 100 columns: every n-th
    /// sample would alias it into a slow wave of a fraction of its swing;
    /// the least and greatest of each column keep its full swing.
    #[test]
    fn a_decimated_trace_keeps_its_peaks() {
        let samples: Vec<f64> = (0..50_000)
            .map(|k| (std::f64::consts::TAU * 20.0 * f64::from(k) / 1e4 + 0.3).sin())
            .collect();
        let points = envelope_points(&samples, 100, |&v| (0.0, v));
        assert!(points.len() <= 200);
        let (lo, hi) = points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        assert!(hi > 0.999 && lo < -0.999, "{lo} {hi}");
        // Each column's pair spans the beat: 500 samples hold 10 beats.
        for pair in points.chunks(2) {
            assert!(pair[1].1 - pair[0].1 > 1.99 || pair[0].1 - pair[1].1 > 1.99);
        }
        // Few samples pass through whole.
        assert_eq!(
            envelope_points(&samples[..150], 100, |&v| (0.0, v)).len(),
            150
        );
    }
}
