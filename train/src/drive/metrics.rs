//! Bench2Drive / CARLA-leaderboard route metrics (docs/CLOSED_LOOP.md).

use serde::Serialize;
use std::collections::BTreeMap;

/// Infraction kinds with their multiplicative penalties (CARLA leaderboard
/// values; the two junction ones are ours, as CARLA's stop-sign infraction).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Infraction {
    CollisionPedestrian,
    CollisionVehicle,
    CollisionStatic,
    CollisionLayout,
    RedLight,
    FailedToYield,
    JunctionBlocked,
}

impl Infraction {
    pub const ALL: [Infraction; 7] = [
        Infraction::CollisionPedestrian,
        Infraction::CollisionVehicle,
        Infraction::CollisionStatic,
        Infraction::CollisionLayout,
        Infraction::RedLight,
        Infraction::FailedToYield,
        Infraction::JunctionBlocked,
    ];

    pub fn penalty(self) -> f64 {
        match self {
            Infraction::CollisionPedestrian => 0.50,
            Infraction::CollisionVehicle => 0.60,
            Infraction::CollisionStatic | Infraction::CollisionLayout => 0.65,
            Infraction::RedLight => 0.70,
            Infraction::FailedToYield | Infraction::JunctionBlocked => 0.80,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Infraction::CollisionPedestrian => "collision_pedestrian",
            Infraction::CollisionVehicle => "collision_vehicle",
            Infraction::CollisionStatic => "collision_static",
            Infraction::CollisionLayout => "collision_layout",
            Infraction::RedLight => "red_light",
            Infraction::FailedToYield => "failed_to_yield",
            Infraction::JunctionBlocked => "junction_blocked",
        }
    }
}

/// Why a route ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum End {
    Completed,
    RouteDeviation,
    Blocked,
    Timeout,
}

/// One route's result (one line of `--per-route`).
#[derive(Debug, Clone, Serialize)]
pub struct RouteResult {
    pub route: u64,
    pub seed: u64,
    pub junctions: usize,
    pub length_m: f32,
    pub end: End,
    /// Route completion in [0, 1].
    pub rc: f64,
    /// Product of the infraction penalties.
    pub penalty: f64,
    /// RC × penalty.
    pub ds: f64,
    pub infractions: BTreeMap<&'static str, u32>,
    pub sim_time_s: f32,
    pub mean_speed: f32,
    /// RMS and max of the longitudinal jerk, m/s³.
    pub jerk_rms: f32,
    pub jerk_max: f32,
    /// RMS and max of the lateral acceleration v²κ, m/s².
    pub lat_acc_rms: f32,
    pub lat_acc_max: f32,
    /// Plans whose output carried the C ABI's fallback flag.
    pub fallbacks: u32,
    /// Planner calls.
    pub plans: u32,
    /// Planner wall time, seconds (not deterministic; kept out of the JSON).
    #[serde(skip)]
    pub plan_seconds: f64,
}

/// Π penalty^count.
pub fn penalty_of(counts: &BTreeMap<&'static str, u32>) -> f64 {
    Infraction::ALL
        .iter()
        .flat_map(|i| {
            let n = counts.get(i.name()).copied().unwrap_or(0) as usize;
            std::iter::repeat_n(i.penalty(), n)
        })
        .product()
}

/// Route completion of a route of `length` reached to arc length `s`.
pub fn route_completion(s: f32, length: f32) -> f64 {
    ((s / length) as f64).clamp(0.0, 1.0)
}

/// Aggregate over routes.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub routes: usize,
    pub ds: f64,
    pub sr: f64,
    pub rc: f64,
    pub penalty: f64,
    pub infractions: BTreeMap<&'static str, u32>,
    /// Infractions per km driven.
    pub infractions_per_km: f64,
    pub ends: BTreeMap<&'static str, u32>,
    pub mean_speed: f64,
    pub jerk_rms: f64,
    pub lat_acc_rms: f64,
    pub lat_acc_max: f64,
    pub fallbacks: u32,
    pub plans: u32,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// A route succeeds when completed without any infraction.
pub fn success(r: &RouteResult) -> bool {
    r.end == End::Completed && r.infractions.values().all(|&c| c == 0)
}

pub fn summarize(rs: &[RouteResult]) -> Summary {
    let mut infractions: BTreeMap<&'static str, u32> =
        Infraction::ALL.iter().map(|i| (i.name(), 0)).collect();
    let mut ends: BTreeMap<&'static str, u32> = BTreeMap::new();
    for r in rs {
        for (k, v) in &r.infractions {
            *infractions.entry(k).or_default() += v;
        }
        let e = match r.end {
            End::Completed => "completed",
            End::RouteDeviation => "route_deviation",
            End::Blocked => "blocked",
            End::Timeout => "timeout",
        };
        *ends.entry(e).or_default() += 1;
    }
    let km: f64 = rs.iter().map(|r| r.rc * r.length_m as f64).sum::<f64>() / 1000.0;
    let total: u32 = infractions.values().sum();
    Summary {
        routes: rs.len(),
        ds: mean(rs.iter().map(|r| r.ds)),
        sr: mean(rs.iter().map(|r| if success(r) { 1.0 } else { 0.0 })),
        rc: mean(rs.iter().map(|r| r.rc)),
        penalty: mean(rs.iter().map(|r| r.penalty)),
        infractions,
        infractions_per_km: if km > 0.0 { total as f64 / km } else { 0.0 },
        ends,
        mean_speed: mean(rs.iter().map(|r| r.mean_speed as f64)),
        jerk_rms: mean(rs.iter().map(|r| r.jerk_rms as f64)),
        lat_acc_rms: mean(rs.iter().map(|r| r.lat_acc_rms as f64)),
        lat_acc_max: rs.iter().map(|r| r.lat_acc_max as f64).fold(0.0, f64::max),
        fallbacks: rs.iter().map(|r| r.fallbacks).sum(),
        plans: rs.iter().map(|r| r.plans).sum(),
    }
}
