//! The simulated rig against independent truth: its own seed (bit-exact
//! streams), the seed paper's Table 2 (recovered by least squares from
//! what the balance reports), and its fault schedule (seen through the
//! real decoder exactly as scheduled).

use firmware_proto::BalanceSample;
use tether_rig::balance::{SampleOrder, SerialSampleDecoder};
use tether_rig::faults::{Fault, ScheduledFault};
use tether_rig::fit::fit_fourier;
use tether_rig::model::{Series, load_builtin};
use tether_rig::simulated_rig::{LocustSimConfig, RigConfig, SimulatedRig};
use tether_rig::stages::{PlatformAxis, PlatformPose};

/// `(first, last, count)` of a list of sample indices, so a failure
/// prints three numbers, not thousands.
fn span<T: Copy + Into<u64>>(v: &[T]) -> (u64, u64, usize) {
    (
        v.first().map_or(0, |x| (*x).into()),
        v.last().map_or(0, |x| (*x).into()),
        v.len(),
    )
}

fn scheduled(at_sample: u64, fault: Fault) -> ScheduledFault {
    ScheduledFault {
        at_sample: Some(at_sample),
        at_s: None,
        fault,
    }
}

/// Everything random switched on.
fn busy_config(seed: u64) -> RigConfig {
    let model = load_builtin("G").unwrap();
    let mut config = RigConfig::reference(&model);
    config.seed = seed;
    config.ideal_actuators = false;
    config.clock_ppm = 35.0;
    config.sensor.noise_counts = 30.0;
    config.sensor.bias_drift = [1e-5; 6];
    config.locust = LocustSimConfig {
        frequency_wander: 0.015,
        turbulence_rms: [2e-4, 2e-4, 5e-6],
        drift_rms: [1e-3, 1e-3, 2e-5],
        random_bouts: Some((0.4, 0.1)),
        ..Default::default()
    };
    config.faults = vec![
        scheduled(
            500,
            Fault::CorruptBytes {
                probability: 0.01,
                duration_s: 0.1,
            },
        ),
        scheduled(2500, Fault::DropFrames { count: 7 }),
    ];
    config
}

fn stream(seed: u64, samples: u64) -> Vec<u8> {
    let model = load_builtin("G").unwrap();
    let mut rig = SimulatedRig::new(&model, busy_config(seed));
    let mut out = Vec::new();
    for k in 0..samples {
        // A commanded pitch sweep, so the realistic stages move.
        let command = PlatformPose {
            pitch: 0.12 + 0.05 * (k as f64 * 3e-3).sin(),
            surge: 0.0,
            heave: 0.0,
        };
        let (sample, _) = rig.step(command, 3.5);
        rig.emit(&sample, &mut out);
    }
    out
}

#[test]
fn the_same_seed_gives_a_byte_identical_stream() {
    let a = stream(11, 5000);
    let b = stream(11, 5000);
    let c = stream(12, 5000);
    assert_eq!(a.len(), b.len());
    assert!(a == b, "two runs with seed 11 differ");
    assert!(a != c, "seeds 11 and 12 gave the same stream");
    println!(
        "seeded determinism: 5000 samples, {} bytes, identical for the same seed",
        a.len()
    );
}

#[test]
fn table_2_reference_series_are_recovered_from_the_balance_readings() {
    let model = load_builtin("R").unwrap();
    let mut config = RigConfig::reference(&model);
    config.sensor.noise_counts = 20.0;
    // The true phase is logged, so the wander may stay on (the seed's ±6%).
    config.locust.frequency_wander = 0.015;
    let mut rig = SimulatedRig::new(&model, config.clone());
    let pose = config.initial_pose;
    let samples = 15 * 10_000;
    let (mut phases, mut x, mut z, mut m) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..samples {
        let (sample, truth) = rig.step(pose, config.tunnel_speed);
        // The host's path: counts → wrench, payload compensated, body axes.
        let measured = rig.sensor().calibration().wrench(&sample.counts);
        let body = config
            .mount
            .to_body(&config.payload.compensate(&measured, &truth.kinematics));
        phases.push(truth.locust.phase);
        x.push(body.force.x);
        z.push(body.force.z);
        m.push(body.moment.y);
    }
    let (mut inside, mut total) = (0, 0);
    println!(
        "{:<6} {:>3} {:>12} {:>12} {:>10} {:>6}",
        "series", "n", "model", "recovered", "se", "|z|"
    );
    for (series, values, unit) in [
        (Series::XRef, &x, 1e-3),
        (Series::ZRef, &z, 1e-3),
        (Series::MRef, &m, 1e-6),
    ] {
        let fit = fit_fourier(&phases, values, 8).unwrap();
        let mut check = |n: usize, which: &str, truth: f64, (value, se): (f64, f64)| {
            let z_score = (value - truth) / se;
            total += 1;
            if z_score.abs() <= 1.96 {
                inside += 1;
            }
            println!(
                "{:<6} {n:>3}{which} {:>12.5} {:>12.5} {:>10.2e} {:>6.2}",
                format!("{series:?}"),
                truth / unit,
                value / unit,
                se / unit,
                z_score.abs()
            );
        };
        check(0, " ", model.table.c(series, 0), fit.mean());
        for n in 1..=8 {
            let (c, phi) = (model.table.c(series, n), model.table.phi(series, n));
            check(n, "a", c * phi.sin(), fit.cos(n));
            check(n, "b", c * phi.cos(), fit.sin(n));
        }
    }
    let fraction = inside as f64 / total as f64;
    println!(
        "{inside} of {total} coefficients ({:.0}%) inside their 95% confidence intervals",
        100.0 * fraction
    );
    assert!(fraction >= 0.9, "only {:.0}% inside", 100.0 * fraction);
}

#[test]
fn every_fault_shows_up_in_the_stream_exactly_as_scheduled() {
    let model = load_builtin("G").unwrap();
    let mut config = RigConfig::reference(&model);
    config.faults = vec![
        scheduled(1000, Fault::DropFrames { count: 10 }),
        scheduled(2000, Fault::DuplicateFrames { count: 3 }),
        scheduled(3000, Fault::ReorderFrames { count: 2 }),
        scheduled(
            4000,
            Fault::CorruptBytes {
                probability: 0.01,
                duration_s: 0.5,
            },
        ),
        scheduled(
            10_000,
            Fault::SaturateChannel {
                channel: 2,
                duration_s: 0.1,
            },
        ),
        scheduled(12_000, Fault::AdcFault { duration_s: 0.05 }),
        scheduled(
            13_000,
            Fault::BiasJump {
                step: [0.0, 0.0, 5e-3, 0.0, 0.0, 0.0],
            },
        ),
        scheduled(14_000, Fault::Disconnect { duration_s: 0.1 }),
        scheduled(16_000, Fault::Stall { duration_s: 0.2 }),
        scheduled(17_000, Fault::LostHeartbeat { duration_s: 0.05 }),
        scheduled(
            17_500,
            Fault::FollowingError {
                axis: PlatformAxis::Pitch,
                offset: 0.05,
                duration_s: 0.01,
            },
        ),
        scheduled(18_000, Fault::DriveFault { code: 0x2310 }),
    ];
    let mut rig = SimulatedRig::new(&model, config.clone());
    let mut bytes = Vec::new();
    let mut truth_samples: Vec<BalanceSample> = Vec::new();
    let mut true_fz = Vec::new();
    let (mut stalled, mut heartbeats_missing, mut following, mut faulted_from) =
        (Vec::new(), Vec::new(), Vec::new(), None);
    for k in 0..20_000u64 {
        let (sample, truth) = rig.step(config.initial_pose, config.tunnel_speed);
        rig.emit(&sample, &mut bytes);
        truth_samples.push(sample);
        true_fz.push(truth.sensor_wrench.force.z);
        if rig.faults().stalled(k) {
            stalled.push(k);
        }
        if truth.platform_faults.following_error[0] != 0.0 {
            following.push(k);
        }
        match rig.platform_heartbeat() {
            None => heartbeats_missing.push(k),
            Some(h) if h.fault_code == 0x2310 && faulted_from.is_none() => faulted_from = Some(k),
            _ => {}
        }
    }
    let mut decoder = SerialSampleDecoder::new();
    let mut delivered = Vec::new();
    decoder.feed(&bytes, 0, |s, o| delivered.push((s.sample, o)), |_| {});
    let stats = *decoder.stats();
    // Drops: one gap of 10 at 1010; disconnect: one gap of 1000 at 15000;
    // reorders: each swapped pair is a gap of 1 then a stale sample.
    let gaps: Vec<(u32, u32)> = delivered
        .iter()
        .filter_map(|(s, o)| match o {
            SampleOrder::AfterGap { missing } => Some((s.sequence, *missing)),
            _ => None,
        })
        .filter(|(seq, _)| !(4000..9000).contains(seq))
        .collect();
    assert_eq!(
        gaps,
        vec![(1010, 10), (3001, 1), (3003, 1), (15_000, 1000)],
        "{stats:?}"
    );
    assert_eq!(stats.duplicates, 3);
    assert!(stats.stale >= 2);
    // Corruption only inside its window, and nothing corrupt delivered.
    assert!(stats.crc_failures + stats.framing_errors > 20, "{stats:?}");
    for (s, _) in &delivered {
        assert_eq!(
            *s, truth_samples[s.sequence as usize],
            "sample {} altered",
            s.sequence
        );
    }
    // Sensor faults on exactly their samples.
    let saturated: Vec<u32> = delivered
        .iter()
        .filter(|(s, _)| s.status.saturated(2))
        .map(|(s, _)| s.sequence)
        .collect();
    assert_eq!(span(&saturated), (10_000, 10_999, 1000));
    let adc: Vec<u32> = delivered
        .iter()
        .filter(|(s, _)| s.status.adc_fault())
        .map(|(s, _)| s.sequence)
        .collect();
    assert_eq!(span(&adc), (12_000, 12_499, 500));
    // The reading less the true load is the bias: it steps by 5 mN at 13000.
    let offset = |k: usize| {
        rig.sensor()
            .calibration()
            .raw_wrench(&truth_samples[k].counts)[2]
            - true_fz[k]
    };
    assert!(
        (offset(13_000) - offset(12_999) - 5e-3).abs() < 1e-7,
        "bias jump"
    );
    assert!((offset(12_999) - offset(12_998)).abs() < 1e-7);
    // Transport and platform faults on exactly their samples.
    assert_eq!(span(&stalled), (16_000, 17_999, 2000));
    assert_eq!(span(&heartbeats_missing), (17_000, 17_499, 500));
    assert_eq!(span(&following), (17_500, 17_599, 100));
    assert_eq!(faulted_from, Some(18_000));
    // The ground truth lists every fault at its sample.
    let starts: Vec<u64> = rig.faults().log.iter().map(|f| f.start_sample).collect();
    assert_eq!(
        starts,
        vec![
            1000, 2000, 3000, 4000, 10_000, 12_000, 13_000, 14_000, 16_000, 17_000, 17_500, 18_000
        ]
    );
}
