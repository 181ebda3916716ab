//! Plain data shared by the runtime and the trainer: poses, trajectories, ego
//! status, driving command, class enums.

use crate::config::{EGO_STATUS_LEN, NUM_COMMANDS, TRAJ_POSES};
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

/// The 8-value ego status fed to the planner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoStatus {
    /// Velocity (vx, vy) in the ego frame, m/s.
    pub velocity: [f32; 2],
    /// Acceleration (ax, ay) in the ego frame, m/s².
    pub acceleration: [f32; 2],
    /// Driving command.
    pub command: Command,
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
        Ok(())
    }

    /// The status whose [`EgoStatus::features`] are `f` (a command one-hot
    /// with exactly one 1.0; values are not range-checked here: see
    /// [`EgoStatus::validate`]).
    pub fn from_features(f: &[f32; EGO_STATUS_LEN]) -> Result<Self, TypeError> {
        let (motion, onehot) = f.split_at(4);
        let mut command = None;
        for (i, &v) in onehot.iter().enumerate() {
            match (v, command) {
                (1.0, None) => command = Some(Command::from_index(i)?),
                (0.0, _) => {}
                _ => return Err(TypeError::CommandOutOfRange),
            }
        }
        match (motion, command) {
            (&[vx, vy, ax, ay], Some(command)) => Ok(Self {
                velocity: [vx, vy],
                acceleration: [ax, ay],
                command,
            }),
            _ => Err(TypeError::CommandOutOfRange),
        }
    }

    /// Feature vector: vx, vy, ax, ay, command one-hot (left, straight, right, unknown).
    pub fn features(&self) -> [f32; EGO_STATUS_LEN] {
        let mut f = [0.0; EGO_STATUS_LEN];
        f[0] = self.velocity[0];
        f[1] = self.velocity[1];
        f[2] = self.acceleration[0];
        f[3] = self.acceleration[1];
        if let Some(slot) = f.get_mut(4 + self.command.index()) {
            *slot = 1.0;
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
}

impl AgentClass {
    /// The class with index `i`.
    pub fn from_index(i: usize) -> Result<Self, TypeError> {
        match i {
            0 => Ok(AgentClass::Vehicle),
            1 => Ok(AgentClass::Pedestrian),
            _ => Err(TypeError::ClassOutOfRange),
        }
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
            class: AgentClass::Vehicle,
            logits: [0.0; crate::config::NUM_AGENT_CLASSES],
        }
    }
}

impl Agent {
    /// Probability that this query is an agent of its class: σ(logit).
    pub fn confidence(&self) -> f32 {
        let l = self.logits.get(self.class as usize).copied().unwrap_or(0.0);
        1.0 / (1.0 + libm::expf(-l))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_features_layout() {
        let e = EgoStatus {
            velocity: [5.0, -0.5],
            acceleration: [0.25, 0.0],
            command: Command::Right,
        };
        assert_eq!(e.features(), [5.0, -0.5, 0.25, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert!(e.validate().is_ok());
    }

    #[test]
    fn ego_from_features_inverts_features() {
        let e = EgoStatus {
            velocity: [3.0, 0.5],
            acceleration: [-1.0, 0.25],
            command: Command::Unknown,
        };
        assert_eq!(EgoStatus::from_features(&e.features()), Ok(e));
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
    }

    #[test]
    fn ego_validation_rejects_bad_values() {
        let mut e = EgoStatus {
            velocity: [f32::NAN, 0.0],
            acceleration: [0.0; 2],
            command: Command::Left,
        };
        assert_eq!(e.validate(), Err(TypeError::NonFinite));
        e.velocity = [0.0, f32::INFINITY];
        assert_eq!(e.validate(), Err(TypeError::NonFinite));
        e.velocity = [-41.0, 0.0];
        assert_eq!(e.validate(), Err(TypeError::OutOfRange));
        e.velocity = [0.0, 0.0];
        e.acceleration = [0.0, 25.0];
        assert_eq!(e.validate(), Err(TypeError::OutOfRange));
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
        assert_eq!(AgentClass::from_index(1), Ok(AgentClass::Pedestrian));
        assert!(AgentClass::from_index(2).is_err());
    }
}
