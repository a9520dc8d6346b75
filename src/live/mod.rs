//! Live data and operator commands over iceoryx2 shared memory.
//!
//! A running `tether run` publishes its state every sample and its events
//! on services named after the rig, and listens for operator commands on
//! a third; `tether monitor` and `tether ctl` are the other ends. The
//! loop never touches shared memory: the log writer thread, which sees
//! every record anyway, publishes them ([`LiveTap`]), and a control thread
//! turns commands into flags the loop reads between samples.
//!
//! The Foxglove live view ([`foxglove`]) hangs off the same writer thread.
//!
//! Every process first removes what dead nodes left behind, so a killed
//! run never blocks the next.

pub mod foxglove;

use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::control::{EventDetail, EventKind, LogRecord, OperatorCommand, Phase};
use crate::log::RecordTap;

/// The state a monitor shows, one a sample.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("tether::LiveState")]
pub struct LiveState {
    pub sample: u64,
    /// [`MODE_RUNNING`] and friends.
    pub mode: u32,
    pub trial: u32,
    pub flying: u32,
    /// 1 while a trial's state is valid (the fields below it).
    pub in_trial: u32,
    pub time_s: f64,
    pub u_m_per_s: f64,
    pub w_m_per_s: f64,
    pub q_rad_per_s: f64,
    pub theta_rad: f64,
    pub alpha_rad: f64,
    pub speed_m_per_s: f64,
    pub x_m: f64,
    pub z_m: f64,
    pub wingbeat_hz: f64,
    pub command_pitch_rad: f64,
    pub command_tunnel_m_per_s: f64,
    pub arrival_to_command_ns: u64,
    pub compute_ns: u64,
    pub wire_lost: u64,
    pub log_dropped: u64,
}

pub const MODE_RUNNING: u32 = 1;
pub const MODE_RETURNING: u32 = 2;
pub const MODE_RESTING: u32 = 3;
pub const MODE_DONE: u32 = 4;
pub const MODE_FAULT: u32 = 5;
pub const MODE_CALIBRATING: u32 = 6;
pub const MODE_ARMED: u32 = 7;

pub fn mode_name(mode: u32) -> &'static str {
    match mode {
        MODE_RUNNING => "running",
        MODE_RETURNING => "returning",
        MODE_RESTING => "resting",
        MODE_DONE => "done",
        MODE_FAULT => "FAULT",
        MODE_CALIBRATING => "calibrating",
        MODE_ARMED => "armed",
        _ => "-",
    }
}

fn mode_of(phase: &Phase) -> u32 {
    match phase {
        Phase::Calibrating { .. } => MODE_CALIBRATING,
        Phase::Armed => MODE_ARMED,
        Phase::Running { .. } => MODE_RUNNING,
        Phase::Returning { .. } => MODE_RETURNING,
        Phase::Resting { .. } => MODE_RESTING,
        Phase::Done => MODE_DONE,
        Phase::Fault { .. } => MODE_FAULT,
    }
}

/// An event, as monitors see it: the log's kind numbering.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("tether::LiveEvent")]
pub struct LiveEvent {
    pub sample: u64,
    /// `tether.v1.Event.Kind`.
    pub kind: i32,
    pub external: u32,
    pub code: i64,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("tether::OperatorRequest")]
pub struct OperatorRequest {
    pub command: u32,
}

#[derive(Debug, thiserror::Error)]
#[error("iceoryx2 ({what}): {problem}")]
pub struct LiveError {
    pub what: String,
    pub problem: String,
}

fn failed(what: &str) -> impl FnOnce(&dyn std::fmt::Debug) -> LiveError + '_ {
    move |problem| LiveError {
        what: what.to_string(),
        problem: format!("{problem:?}"),
    }
}

/// The three services of a rig.
pub fn service_name(rig: &str, which: &str) -> Result<ServiceName, LiveError> {
    ServiceName::new(&format!("tether/{rig}/{which}")).map_err(|e| failed("service name")(&e))
}

fn node() -> Result<Node<ipc::Service>, LiveError> {
    remove_half_made_services();
    // A node that goes cleans up after other, dead nodes by default; a
    // run's end must not wait on another process's remains (one killed
    // while this run flew), so only a new node cleans up, after the
    // sweep above.
    let mut config = Config::global_config().clone();
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    NodeBuilder::new()
        .config(&config)
        // Ctrl-C and SIGTERM are the controller's, for its clean stop.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| {
            let mut error = failed("node")(&e);
            if let Some(path) = inaccessible_ipc_path() {
                error.problem = format!(
                    "{}: a permissions problem: this user cannot write {} (the live services' shared memory); run as the user who owns it, or give this user access",
                    error.problem,
                    path.display()
                );
            }
            error
        })
}

/// A directory iceoryx2 keeps its nodes and services in that this user
/// cannot write, when there is one: iceoryx2 itself reports only an
/// internal error.
fn inaccessible_ipc_path() -> Option<std::path::PathBuf> {
    let root = std::path::PathBuf::from(Config::global_config().global.root_path().to_string());
    let mut paths = vec![std::path::PathBuf::from("/dev/shm"), root.clone()];
    if let Ok(entries) = std::fs::read_dir(&root) {
        paths.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
    }
    // Whether a file can be made there is what iceoryx2 needs.
    let writable = |dir: &std::path::Path| {
        let probe = dir.join(format!(".tether-access-{}", std::process::id()));
        let made = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&probe)
            .is_ok();
        if made {
            let _ = std::fs::remove_file(&probe);
        }
        made
    };
    paths
        .into_iter()
        .find(|path| path.is_dir() && !writable(path))
}

/// One of the rig's services, with the settings every end agrees on: a
/// slow subscriber loses old samples instead of blocking the publisher.
fn open<T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    rig: &str,
    which: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
    LiveError,
> {
    node.service_builder(&service_name(rig, which)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(1024)
        .open_or_create()
        .map_err(|e| failed(which)(&e))
}

/// Whether a live `tether run` already publishes this rig's state. Two
/// runs on one rig would fight over its services (and, on a real rig, its
/// hardware), so the second refuses to start. (Two started in the same
/// instant can both pass; the check is for the operator's mistake.)
pub fn rig_in_use(rig: &str) -> Result<bool, LiveError> {
    use iceoryx2::service::port_factory::PortFactory;
    quiet();
    remove_dead_nodes();
    let node = node()?;
    let service = open::<LiveState>(&node, rig, "state")?;
    Ok(service.dynamic_config().number_of_publishers() > 0)
}

/// How long a segment may stay 0 bytes and write-only, or a static config
/// read-write, while its creator finishes it: iceoryx2 does so right after
/// creating it, and waits half a second (its `creation_timeout`) for
/// another process's.
const UNFINISHED_AFTER: std::time::Duration = std::time::Duration::from_secs(1);

/// Where iceoryx2 keeps each service's static config, a file per service.
pub fn static_config_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(Config::global_config().global.service_dir().to_string())
}

/// Removes what a process killed while it made a live service left
/// half-made, which iceoryx2 (0.10) would otherwise wait on:
/// - a shared-memory segment of 0 bytes, write-only (its mark of a
///   segment not yet sized): cleaning up after the dead node that made
///   it, iceoryx2 retries a mapping of size 0 forever;
/// - a service's static config still read-write (its lock until the
///   creator unlocks it, read-only, once the service is made): every
///   later open of that service name fails, `HangsInCreation`, for as
///   long as the file stays. A rig's services are named by the rig, and
///   the tests' rigs by their process's pid, so a pid used again found
///   the remains of a run long gone (found in 22 such files here).
///
/// One younger than [`UNFINISHED_AFTER`] may be a live creator's: it is
/// waited on until it is finished or has aged past that. Returns how many
/// were removed.
pub fn remove_half_made_services() -> usize {
    use std::os::unix::fs::PermissionsExt;
    let global = &Config::global_config().global;
    let prefix = global.prefix.to_string();
    let service_dir = static_config_dir();
    let unfinished = || -> Vec<(std::path::PathBuf, std::time::Duration)> {
        let in_dir = |dir: &std::path::Path,
                      half_made: &dyn Fn(&std::fs::Metadata, &str) -> bool| {
            std::fs::read_dir(dir)
                .into_iter()
                .flatten()
                .flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let meta = e.metadata().ok()?;
                    let age = meta.modified().ok()?.elapsed().unwrap_or_default();
                    (name.starts_with(&prefix) && meta.is_file() && half_made(&meta, &name))
                        .then(|| (e.path(), age))
                })
                .collect::<Vec<_>>()
        };
        let mode = |meta: &std::fs::Metadata| meta.permissions().mode() & 0o777;
        let mut found = in_dir(std::path::Path::new("/dev/shm"), &|meta, _| {
            meta.len() == 0 && mode(meta) == 0o200
        });
        found.extend(in_dir(&service_dir, &|meta, name| {
            name.ends_with(".service") && mode(meta) == 0o600
        }));
        found
    };
    let give_up = std::time::Instant::now() + UNFINISHED_AFTER;
    let mut removed = 0;
    loop {
        let found = unfinished();
        for (path, age) in &found {
            if *age >= UNFINISHED_AFTER && std::fs::remove_file(path).is_ok() {
                removed += 1;
            }
        }
        let young = found.iter().any(|(_, age)| *age < UNFINISHED_AFTER);
        if !young || std::time::Instant::now() >= give_up {
            return removed;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Removes the shared-memory leftovers of dead processes (a run killed
/// with `kill -9`); returns how many dead nodes were cleaned.
pub fn remove_dead_nodes() -> usize {
    quiet();
    remove_half_made_services();
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The writer thread's publisher of live state and events.
pub struct LiveTap {
    _node: Node<ipc::Service>,
    state: Publisher<ipc::Service, LiveState, ()>,
    events: Publisher<ipc::Service, LiveEvent, ()>,
    mode: u32,
    last: LiveState,
}

impl LiveTap {
    pub fn new(rig: &str) -> Result<Self, LiveError> {
        quiet();
        let node = node()?;
        let state = open::<LiveState>(&node, rig, "state")?
            .publisher_builder()
            .create()
            .map_err(|e| failed("state publisher")(&e))?;
        let events = open::<LiveEvent>(&node, rig, "events")?
            .publisher_builder()
            .create()
            .map_err(|e| failed("event publisher")(&e))?;
        Ok(Self {
            _node: node,
            state,
            events,
            mode: MODE_RUNNING,
            last: LiveState::default(),
        })
    }
}

impl LiveTap {
    /// Publishes `phase` as the mode until the first phase event: a
    /// session that starts calibrating is not shown running.
    pub fn starting_in(mut self, phase: Option<Phase>) -> Self {
        if let Some(phase) = phase {
            self.mode = mode_of(&phase);
        }
        self
    }
}

impl RecordTap for LiveTap {
    fn record(&mut self, record: &LogRecord, wire_lost: u64, log_dropped: u64) {
        match record {
            LogRecord::Sample(r) => {
                let mut live = LiveState {
                    sample: r.sample,
                    mode: self.mode,
                    flying: u32::from(r.flight.flying),
                    wingbeat_hz: r.flight.frequency_hz,
                    command_pitch_rad: r.command.pose.pitch,
                    command_tunnel_m_per_s: r.command.tunnel_speed,
                    arrival_to_command_ns: r.arrival_to_command_ns,
                    compute_ns: u64::from(r.compute_ns),
                    wire_lost,
                    log_dropped,
                    ..self.last
                };
                match &r.state {
                    Some(s) => {
                        live.in_trial = 1;
                        live.trial = s.trial;
                        live.time_s = s.time;
                        [
                            live.u_m_per_s,
                            live.w_m_per_s,
                            live.q_rad_per_s,
                            live.theta_rad,
                        ] = s.state;
                        live.alpha_rad = s.alpha;
                        live.speed_m_per_s = s.speed;
                        [live.x_m, live.z_m] = s.position;
                    }
                    None => live.in_trial = 0,
                }
                self.last = live;
                // A monitor that is not there, or not keeping up, is no
                // reason to disturb the log.
                let _ = self.state.send_copy(live);
            }
            LogRecord::Event(e, _) => {
                if let EventDetail::Phase(phase) = &e.detail {
                    self.mode = mode_of(phase);
                }
                let (kind, code) = crate::log::writer::event_kind_and_code(e);
                let _ = self.events.send_copy(LiveEvent {
                    sample: e.sample,
                    kind: kind as i32,
                    external: u32::from(matches!(
                        e.kind,
                        EventKind::Operator
                            | EventKind::LinkHold
                            | EventKind::Fault { external: true }
                    )),
                    code,
                });
            }
        }
    }
}

/// The last operator command received, as its code (0: none), for the
/// loop to read between samples.
pub static OPERATOR_REQUEST: AtomicU32 = AtomicU32::new(0);

/// Takes the pending operator command, if any.
pub fn take_operator_request() -> Option<OperatorCommand> {
    OperatorCommand::from_code(OPERATOR_REQUEST.swap(0, Ordering::Relaxed))
}

/// Listens for operator commands on the rig's control service until
/// `done` is set, posting each to [`OPERATOR_REQUEST`].
pub fn listen_for_commands(
    rig: &str,
    done: &std::sync::atomic::AtomicBool,
) -> Result<(), LiveError> {
    let node = node()?;
    let subscriber: Subscriber<ipc::Service, OperatorRequest, ()> =
        open::<OperatorRequest>(&node, rig, "control")?
            .subscriber_builder()
            .create()
            .map_err(|e| failed("control subscriber")(&e))?;
    while !done.load(Ordering::Relaxed) {
        while let Ok(Some(sample)) = subscriber.receive() {
            OPERATOR_REQUEST.store(sample.payload().command, Ordering::Relaxed);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    Ok(())
}

/// Sends an operator command to the rig's running `tether run` and waits
/// until the run logs it; returns the sample it was applied before.
pub fn send_command(rig: &str, command: OperatorCommand) -> Result<u64, LiveError> {
    quiet();
    remove_dead_nodes();
    // Subscribe to the events first, so the acknowledgement cannot be missed.
    let monitor = LiveMonitor::open(rig)?;
    let node = node()?;
    let publisher = open::<OperatorRequest>(&node, rig, "control")?
        .publisher_builder()
        .create()
        .map_err(|e| failed("control publisher")(&e))?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(3);
    let (mut states, mut events) = (Vec::new(), Vec::new());
    let mut delivered = false;
    // The publisher stays alive until the run has taken the command: a
    // sample whose publisher has gone is never received.
    while std::time::Instant::now() < deadline {
        if !delivered {
            delivered = publisher
                .send_copy(OperatorRequest {
                    command: command.code(),
                })
                .map_err(|e| failed("send")(&e))?
                > 0;
        }
        states.clear();
        monitor.poll(&mut states, &mut events);
        if let Some(e) = events.iter().find(|e| {
            e.kind == crate::log::schema::event::Kind::Operator as i32
                && e.code == i64::from(command.code())
        }) {
            return Ok(e.sample);
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    Err(LiveError {
        what: format!("tether/{rig}/control"),
        problem: if delivered {
            "the command was delivered but no run acknowledged it within 3 s".into()
        } else {
            "no tether run is listening on this rig".into()
        },
    })
}

/// iceoryx2 says when it found no config file; the defaults are ours.
fn quiet() {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
}

/// A monitor's subscriptions.
pub struct LiveMonitor {
    _node: Node<ipc::Service>,
    state: Subscriber<ipc::Service, LiveState, ()>,
    events: Subscriber<ipc::Service, LiveEvent, ()>,
}

impl LiveMonitor {
    pub fn open(rig: &str) -> Result<Self, LiveError> {
        quiet();
        remove_dead_nodes();
        let node = node()?;
        let state = open::<LiveState>(&node, rig, "state")?
            .subscriber_builder()
            .create()
            .map_err(|e| failed("state subscriber")(&e))?;
        let events = open::<LiveEvent>(&node, rig, "events")?
            .subscriber_builder()
            .create()
            .map_err(|e| failed("event subscriber")(&e))?;
        Ok(Self {
            _node: node,
            state,
            events,
        })
    }

    /// Every state received since the last call, and the events.
    pub fn poll(&self, states: &mut Vec<LiveState>, events: &mut Vec<LiveEvent>) {
        while let Ok(Some(sample)) = self.state.receive() {
            states.push(*sample.payload());
        }
        while let Ok(Some(sample)) = self.events.receive() {
            events.push(*sample.payload());
        }
    }
}
