//! Plain data shared by the runtime and the trainer: poses, trajectories, ego
//! status, driving command, class enums.

use crate::config::{
    EGO_SIGNAL_FEATURE, EGO_STATUS_LEN, NUM_COMMANDS, SIGNAL_FEATURE_MAX_M, TRAJ_POSES,
};
use serde::{Deserialize, Serialize};

/// Errors constructing the shared types from raw values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TypeError {
    /// A command index outside 0..NUM_COMMANDS.
    CommandOutOfRange,
    /// A class index outside its enum.
    ClassOutOfRange,
    /// A non-finite value where a finite one is required.
    NonFinite,
    /// A finite value outside the documented physical range.
    OutOfRange,
    /// A signal one-hot that is neither all zero (unknown) nor a single 1.0.
    SignalOutOfRange,
}

/// One pose in the ego frame: x forward, y left (metres), heading CCW (radians).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Forward position in metres.
    pub x: f32,
    /// Leftward position in metres.
    pub y: f32,
    /// Heading, counter-clockwise from +x, radians.
    pub heading: f32,
}

/// A planned or ground-truth trajectory: poses at 0.5 s, 1.0 s, … 4.0 s.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Trajectory {
    /// The eight future poses (t = 0 is implicit: the ego at the origin).
    pub poses: [Pose; TRAJ_POSES],
}

impl Trajectory {
    /// True when every coordinate is finite.
    pub fn is_finite(&self) -> bool {
        self.poses
            .iter()
            .all(|p| p.x.is_finite() && p.y.is_finite() && p.heading.is_finite())
    }
}

/// High-level driving command from the route (NAVSIM's one-hot of four).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    /// Turn left at the next junction.
    Left = 0,
    /// Go straight / follow the road.
    Straight = 1,
    /// Turn right at the next junction.
    Right = 2,
    /// No command known.
    Unknown = 3,
}

impl Command {
    /// Every command, in one-hot index order.
    pub const ALL: [Command; NUM_COMMANDS] = [
        Command::Left,
        Command::Straight,
        Command::Right,
        Command::Unknown,
    ];

    /// The command with one-hot index `i`.
    pub fn from_index(i: usize) -> Result<Self, TypeError> {
        Self::ALL
            .get(i)
            .copied()
            .ok_or(TypeError::CommandOutOfRange)
    }

    /// One-hot index.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Maximum |velocity| component accepted by the planner (m/s).
pub const EGO_MAX_ABS_VELOCITY: f32 = 40.0;
/// Maximum |acceleration| component accepted by the planner (m/s²).
pub const EGO_MAX_ABS_ACCEL: f32 = 20.0;

/// Nearest stop-line distance accepted with a known signal (m): slightly
/// negative is allowed, the ego may be crossing the line.
pub const SIGNAL_MIN_DISTANCE_M: f32 = -10.0;
/// Farthest stop-line distance accepted with a known signal (m).
pub const SIGNAL_MAX_DISTANCE_M: f32 = 1000.0;

/// State of the traffic signal governing the ego's route.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SignalState {
    /// No signal on the route ahead, or its state is not known (e.g. the
    /// signal pipeline failed): the planner gets no signal features.
    #[default]
    Unknown = 0,
    /// Red: stop before the stop line.
    Red = 1,
    /// Amber: about to turn red.
    Amber = 2,
    /// Green: proceed.
    Green = 3,
}

impl SignalState {
    /// Every state, in `repr` order.
    pub const ALL: [SignalState; 4] = [
        SignalState::Unknown,
        SignalState::Red,
        SignalState::Amber,
        SignalState::Green,
    ];

    /// The state with `repr` value `i`.
    pub fn from_index(i: usize) -> Result<Self, TypeError> {
        Self::ALL.get(i).copied().ok_or(TypeError::SignalOutOfRange)
    }
}

/// The traffic signal governing the ego's route and its stop line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
// Scene files are strict: a misspelt field must not go unnoticed.
#[serde(deny_unknown_fields)]
pub struct Signal {
    /// The signal's state (`Unknown` = none or unknown).
    pub state: SignalState,
    /// Distance along the route from the ego origin to the stop line (m);
    /// ignored when `state` is `Unknown`.
    pub stop_distance_m: f32,
}

/// The 12-value ego status fed to the planner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoStatus {
    /// Velocity (vx, vy) in the ego frame, m/s.
    pub velocity: [f32; 2],
    /// Acceleration (ax, ay) in the ego frame, m/s².
    pub acceleration: [f32; 2],
    /// Driving command.
    pub command: Command,
    /// Traffic signal on the route ahead.
    pub signal: Signal,
}

impl EgoStatus {
    /// Checks the values are finite and physically plausible.
    pub fn validate(&self) -> Result<(), TypeError> {
        let v = self.velocity.iter().chain(self.acceleration.iter());
        if !v.clone().all(|x| x.is_finite()) {
            return Err(TypeError::NonFinite);
        }
        if self.velocity.iter().any(|x| x.abs() > EGO_MAX_ABS_VELOCITY)
            || self
                .acceleration
                .iter()
                .any(|x| x.abs() > EGO_MAX_ABS_ACCEL)
        {
            return Err(TypeError::OutOfRange);
        }
        // An unknown signal's distance never reaches the network (features()
        // writes 0), so any value, NaN included, is accepted there.
        if self.signal.state != SignalState::Unknown {
            let d = self.signal.stop_distance_m;
            if !d.is_finite() {
                return Err(TypeError::NonFinite);
            }
            if !(SIGNAL_MIN_DISTANCE_M..=SIGNAL_MAX_DISTANCE_M).contains(&d) {
                return Err(TypeError::OutOfRange);
            }
        }
        Ok(())
    }

    /// The status whose [`EgoStatus::features`] are `f` (a command one-hot
    /// with exactly one 1.0; a signal one-hot with at most one 1.0, all zero
    /// = `Unknown` with distance 0; values are not range-checked here: see
    /// [`EgoStatus::validate`]).
    pub fn from_features(f: &[f32; EGO_STATUS_LEN]) -> Result<Self, TypeError> {
        let (motion, rest) = f.split_at(4);
        let (onehot, signal) = rest.split_at(NUM_COMMANDS);
        let mut command = None;
        for (i, &v) in onehot.iter().enumerate() {
            match (v, command) {
                (1.0, None) => command = Some(Command::from_index(i)?),
                (0.0, _) => {}
                _ => return Err(TypeError::CommandOutOfRange),
            }
        }
        let signal = match signal {
            &[red, amber, green, distance] => {
                let mut state = SignalState::Unknown;
                for (v, s) in [
                    (red, SignalState::Red),
                    (amber, SignalState::Amber),
                    (green, SignalState::Green),
                ] {
                    match (v, state) {
                        (1.0, SignalState::Unknown) => state = s,
                        (0.0, _) => {}
                        _ => return Err(TypeError::SignalOutOfRange),
                    }
                }
                // features() writes 0 for an unknown signal; anything else
                // is not a feature vector it produced.
                if state == SignalState::Unknown && distance != 0.0 {
                    return Err(TypeError::SignalOutOfRange);
                }
                Signal {
                    state,
                    stop_distance_m: distance,
                }
            }
            _ => return Err(TypeError::SignalOutOfRange),
        };
        match (motion, command) {
            (&[vx, vy, ax, ay], Some(command)) => Ok(Self {
                velocity: [vx, vy],
                acceleration: [ax, ay],
                command,
                signal,
            }),
            _ => Err(TypeError::CommandOutOfRange),
        }
    }

    /// Feature vector: vx, vy, ax, ay, command one-hot (left, straight,
    /// right, unknown), signal one-hot (red, amber, green), stop distance
    /// clamped to [0, `SIGNAL_FEATURE_MAX_M`]. An unknown signal gives four
    /// zeros, whatever its distance.
    pub fn features(&self) -> [f32; EGO_STATUS_LEN] {
        let mut f = [0.0; EGO_STATUS_LEN];
        f[0] = self.velocity[0];
        f[1] = self.velocity[1];
        f[2] = self.acceleration[0];
        f[3] = self.acceleration[1];
        if let Some(slot) = f.get_mut(4 + self.command.index()) {
            *slot = 1.0;
        }
        let s = self.signal;
        if s.state != SignalState::Unknown {
            // Red = 1 → the first signal feature.
            if let Some(slot) = f.get_mut(EGO_SIGNAL_FEATURE + s.state as usize - 1) {
                *slot = 1.0;
            }
            // fmaxf/fminf drop a NaN (validate rejects one before planning).
            f[EGO_SIGNAL_FEATURE + 3] =
                libm::fminf(libm::fmaxf(s.stop_distance_m, 0.0), SIGNAL_FEATURE_MAX_M);
        }
        f
    }
}

/// BEV semantic classes (Transfuser's seven), in label index order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SemanticClass {
    /// Nothing of interest.
    Background = 0,
    /// Drivable road surface (lanes, intersections).
    Road = 1,
    /// Walkways and crosswalks.
    Walkway = 2,
    /// Lane centrelines.
    Centerline = 3,
    /// Static objects (barriers, cones, debris).
    StaticObject = 4,
    /// Vehicles (moving or parked).
    Vehicle = 5,
    /// Pedestrians.
    Pedestrian = 6,
}

impl SemanticClass {
    /// Every class in label order.
    pub const ALL: [SemanticClass; 7] = [
        SemanticClass::Background,
        SemanticClass::Road,
        SemanticClass::Walkway,
        SemanticClass::Centerline,
        SemanticClass::StaticObject,
        SemanticClass::Vehicle,
        SemanticClass::Pedestrian,
    ];

    /// The class with label `i`.
    pub fn from_index(i: usize) -> Result<Self, TypeError> {
        Self::ALL.get(i).copied().ok_or(TypeError::ClassOutOfRange)
    }
}

/// Classes of detected agents (the perception decoder's class head).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentClass {
    /// A car, truck or bus.
    Vehicle = 0,
    /// A pedestrian.
    Pedestrian = 1,
    /// A bicycle and its rider (a vulnerable road user on the carriageway).
    Bicycle = 2,
}

impl AgentClass {
    /// Every class in logit order.
    pub const ALL: [AgentClass; crate::config::NUM_AGENT_CLASSES] = [
        AgentClass::Vehicle,
        AgentClass::Pedestrian,
        AgentClass::Bicycle,
    ];

    /// The class with index `i`.
    pub fn from_index(i: usize) -> Result<Self, TypeError> {
        Self::ALL.get(i).copied().ok_or(TypeError::ClassOutOfRange)
    }
}

/// A detected agent (one per agent query of the perception decoder).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agent {
    /// Box centre, forward (m, |x| ≤ `AGENT_XY_RANGE`).
    pub x: f32,
    /// Box centre, left (m).
    pub y: f32,
    /// Heading, CCW radians.
    pub heading: f32,
    /// Length (m, as regressed).
    pub length: f32,
    /// Width (m, as regressed).
    pub width: f32,
    /// Speed along the heading (m/s, as regressed; negative = reversing).
    pub speed: f32,
    /// The more likely class (first on ties).
    pub class: AgentClass,
    /// Class logits (independent sigmoids; both low = no agent).
    pub logits: [f32; crate::config::NUM_AGENT_CLASSES],
}

impl Default for Agent {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            length: 0.0,
            width: 0.0,
            speed: 0.0,
            class: AgentClass::Vehicle,
            logits: [0.0; crate::config::NUM_AGENT_CLASSES],
        }
    }
}

impl Agent {
    /// The detection head's box values, in its output order: x, y, heading,
    /// length, width, speed.
    pub fn box_values(&self) -> [f32; crate::config::AGENT_BOX_LEN] {
        [
            self.x,
            self.y,
            self.heading,
            self.length,
            self.width,
            self.speed,
        ]
    }

    /// Probability that this query is an agent of its class: σ(logit).
    pub fn confidence(&self) -> f32 {
        let l = self.logits.get(self.class as usize).copied().unwrap_or(0.0);
        1.0 / (1.0 + libm::expf(-l))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NO_SIGNAL: Signal = Signal {
        state: SignalState::Unknown,
        stop_distance_m: 0.0,
    };

    #[test]
    fn ego_features_layout() {
        let mut e = EgoStatus {
            velocity: [5.0, -0.5],
            acceleration: [0.25, 0.0],
            command: Command::Right,
            signal: NO_SIGNAL,
        };
        let motion = [5.0, -0.5, 0.25, 0.0, 0.0, 0.0, 1.0, 0.0];
        let with = |s: [f32; 4]| {
            let mut f = [0.0; EGO_STATUS_LEN];
            f[..8].copy_from_slice(&motion);
            f[8..].copy_from_slice(&s);
            f
        };
        assert_eq!(e.features(), with([0.0; 4]));
        assert!(e.validate().is_ok());
        // An unknown signal's distance is ignored, whatever it is.
        e.signal.stop_distance_m = 12.0;
        assert_eq!(e.features(), with([0.0; 4]));
        e.signal = Signal {
            state: SignalState::Red,
            stop_distance_m: 12.5,
        };
        assert_eq!(e.features(), with([1.0, 0.0, 0.0, 12.5]));
        e.signal.state = SignalState::Amber;
        assert_eq!(e.features(), with([0.0, 1.0, 0.0, 12.5]));
        e.signal.state = SignalState::Green;
        assert_eq!(e.features(), with([0.0, 0.0, 1.0, 12.5]));
        // The distance feature is clamped to [0, SIGNAL_FEATURE_MAX_M].
        e.signal.stop_distance_m = -3.0;
        assert_eq!(e.features(), with([0.0, 0.0, 1.0, 0.0]));
        e.signal.stop_distance_m = 500.0;
        assert_eq!(e.features(), with([0.0, 0.0, 1.0, SIGNAL_FEATURE_MAX_M]));
        assert!(e.validate().is_ok());
        assert_eq!(crate::config::EGO_FEATURE_SCALE[11], 1.0 / 40.0);
    }

    #[test]
    fn ego_from_features_inverts_features() {
        let mut e = EgoStatus {
            velocity: [3.0, 0.5],
            acceleration: [-1.0, 0.25],
            command: Command::Unknown,
            signal: NO_SIGNAL,
        };
        assert_eq!(EgoStatus::from_features(&e.features()), Ok(e));
        for state in [SignalState::Red, SignalState::Amber, SignalState::Green] {
            e.signal = Signal {
                state,
                stop_distance_m: 31.25,
            };
            assert_eq!(EgoStatus::from_features(&e.features()), Ok(e));
        }
        e.signal = NO_SIGNAL;
        let mut f = e.features();
        f[4] = 1.0; // two commands
        assert_eq!(
            EgoStatus::from_features(&f),
            Err(TypeError::CommandOutOfRange)
        );
        f[4] = 0.5;
        f[7] = 0.0;
        assert_eq!(
            EgoStatus::from_features(&f),
            Err(TypeError::CommandOutOfRange)
        );
        f[4] = 0.0; // none
        assert_eq!(
            EgoStatus::from_features(&f),
            Err(TypeError::CommandOutOfRange)
        );
        let bad_signal = |s: [f32; 4]| {
            let mut f = e.features();
            f[8..].copy_from_slice(&s);
            EgoStatus::from_features(&f)
        };
        let sig = Err(TypeError::SignalOutOfRange);
        assert_eq!(bad_signal([1.0, 1.0, 0.0, 5.0]), sig); // two states
        assert_eq!(bad_signal([0.0, 1.0, 1.0, 5.0]), sig);
        assert_eq!(bad_signal([0.5, 0.0, 0.0, 5.0]), sig); // not 0 / 1
        assert_eq!(bad_signal([0.0, f32::NAN, 0.0, 5.0]), sig);
        assert_eq!(bad_signal([0.0, 0.0, 0.0, 5.0]), sig); // unknown, distance ≠ 0
        assert_eq!(
            bad_signal([0.0, 0.0, 0.0, 0.0]).map(|e| e.signal),
            Ok(NO_SIGNAL)
        );
    }

    #[test]
    fn ego_validation_rejects_bad_values() {
        let mut e = EgoStatus {
            velocity: [f32::NAN, 0.0],
            acceleration: [0.0; 2],
            command: Command::Left,
            signal: NO_SIGNAL,
        };
        assert_eq!(e.validate(), Err(TypeError::NonFinite));
        e.velocity = [0.0, f32::INFINITY];
        assert_eq!(e.validate(), Err(TypeError::NonFinite));
        e.velocity = [-41.0, 0.0];
        assert_eq!(e.validate(), Err(TypeError::OutOfRange));
        e.velocity = [0.0, 0.0];
        e.acceleration = [0.0, 25.0];
        assert_eq!(e.validate(), Err(TypeError::OutOfRange));
        e.acceleration = [0.0, 0.0];
        assert_eq!(e.validate(), Ok(()));
    }

    #[test]
    fn ego_validation_of_the_signal() {
        let mut e = EgoStatus {
            velocity: [8.0, 0.0],
            acceleration: [0.0; 2],
            command: Command::Straight,
            signal: NO_SIGNAL,
        };
        // Unknown: the distance is ignored, even NaN or out of range, and
        // never reaches the network.
        for d in [f32::NAN, f32::INFINITY, -1e9, 1e9] {
            e.signal.stop_distance_m = d;
            assert_eq!(e.validate(), Ok(()));
            assert_eq!(e.features()[8..], [0.0; 4]);
        }
        for state in [SignalState::Red, SignalState::Amber, SignalState::Green] {
            e.signal.state = state;
            for d in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                e.signal.stop_distance_m = d;
                assert_eq!(e.validate(), Err(TypeError::NonFinite));
            }
            for d in [-10.5, 1000.5, -1e9] {
                e.signal.stop_distance_m = d;
                assert_eq!(e.validate(), Err(TypeError::OutOfRange));
            }
            // Slightly negative: the ego is crossing the line.
            for d in [
                SIGNAL_MIN_DISTANCE_M,
                -0.5,
                0.0,
                40.0,
                SIGNAL_MAX_DISTANCE_M,
            ] {
                e.signal.stop_distance_m = d;
                assert_eq!(e.validate(), Ok(()));
            }
        }
    }

    #[test]
    fn signal_state_indices() {
        for (i, s) in SignalState::ALL.iter().enumerate() {
            assert_eq!(SignalState::from_index(i), Ok(*s));
            assert_eq!(*s as usize, i);
        }
        assert_eq!(SignalState::from_index(4), Err(TypeError::SignalOutOfRange));
        assert_eq!(Signal::default(), NO_SIGNAL);
    }

    #[test]
    fn index_round_trips() {
        for (i, c) in Command::ALL.iter().enumerate() {
            assert_eq!(Command::from_index(i), Ok(*c));
            assert_eq!(c.index(), i);
        }
        assert_eq!(Command::from_index(4), Err(TypeError::CommandOutOfRange));
        for (i, c) in SemanticClass::ALL.iter().enumerate() {
            assert_eq!(SemanticClass::from_index(i), Ok(*c));
            assert_eq!(*c as usize, i);
        }
        assert!(SemanticClass::from_index(7).is_err());
        for (i, c) in AgentClass::ALL.iter().enumerate() {
            assert_eq!(AgentClass::from_index(i), Ok(*c));
            assert_eq!(*c as usize, i);
        }
        assert_eq!(AgentClass::from_index(1), Ok(AgentClass::Pedestrian));
        assert!(AgentClass::from_index(3).is_err());
    }
}
