//! Coverage of the situations real road networks show and the first world
//! lacked (issue 16): queues (the ego stopped 2–10 m behind a stopped
//! vehicle, the expert waiting), starts near and inside junctions with the
//! ego frame turned against the roads, and a low draft rejection rate.

use super::*;
use diffrefiner::config::EGO_LENGTH_M;
use rayon::prelude::*;

/// Per-scene facts the coverage assertions count.
struct Facts {
    rejected: u32,
    stopped: bool,
    leader_within_5m: bool,
    expert_waits: bool,
    in_junction: bool,
    mid_turn: bool,
    stratum: crate::scorer::strata::Stratum,
    signal: diffrefiner::Signal,
    /// What the scene's own lights and route give ([`derive_signal`]).
    derived: diffrefiner::Signal,
}

fn facts(i: u64) -> Facts {
    let g = generate_full(Split::Train, 0, i);
    let s = &g.scene;
    let v = s.ego.velocity[0];
    let front = EGO_LENGTH_M / 2.0;
    let leader_within_5m = s.agents.iter().any(|a| {
        let st = a.states[0];
        let rear = st.x - a.length / 2.0;
        a.kind == AgentKind::Vehicle
            && st.speed < 0.5
            && st.y.abs() < 1.5
            && rear > front
            && rear - front <= 5.0
    });
    let e0 = g.trace.ego[0];
    let in_junction = g
        .draft
        .world
        .junction
        .as_ref()
        .is_some_and(|j| geom::point_in_polygon(&j.polygon, [e0.x, e0.y]));
    // Mid-turn: inside the box, turned ≥ 15° from the approach (+x).
    let mid_turn = in_junction && geom::wrap_angle(e0.h).abs() > 0.26;
    let last = s.expert.poses[diffrefiner::config::TRAJ_POSES - 1];
    Facts {
        rejected: g.rejected,
        stopped: v < 1.0,
        leader_within_5m,
        expert_waits: last.x.dhypot(last.y) <= 1.0,
        in_junction,
        mid_turn,
        stratum: crate::scorer::strata::Stratum::of(s),
        signal: s.ego.signal,
        derived: derive_signal(s),
    }
}

#[test]
fn queues_junction_starts_and_rejections() {
    const N: u64 = 1500;
    let f: Vec<Facts> = (0..N).into_par_iter().map(facts).collect();
    let share = |p: &dyn Fn(&Facts) -> bool| f.iter().filter(|x| p(x)).count() as f64 / N as f64;
    let stopped = share(&|x| x.stopped);
    let queued = share(&|x| x.stopped && x.leader_within_5m);
    let waits = share(&|x| x.stopped && x.leader_within_5m && x.expert_waits);
    let in_junction = share(&|x| x.in_junction);
    let mid_turn = share(&|x| x.mid_turn);
    let all_rejected = share(&|x| x.rejected >= MAX_DRAFTS);
    let mean_rejected = f.iter().map(|x| x.rejected as f64).sum::<f64>() / N as f64;
    println!(
        "stopped {stopped:.3} queued {queued:.3} waits {waits:.3} in_junction {in_junction:.3} \
         mid_turn {mid_turn:.3} mean_rejected {mean_rejected:.2} all_rejected {all_rejected:.4}"
    );
    // The held-out real maps had 58 of 300 scenes stopped close behind a
    // standing vehicle; the world must teach that situation, mostly waiting.
    assert!(queued >= 0.06, "queued {queued}");
    assert!(waits >= 0.5 * queued, "waits {waits} of queued {queued}");
    assert!(in_junction >= 0.04, "in_junction {in_junction}");
    assert!(mid_turn >= 0.015, "mid_turn {mid_turn}");
    assert!(
        all_rejected <= 0.02,
        "all drafts rejected in {all_rejected}"
    );
    // The signal input: present in scenes with lights ahead, red often
    // enough to learn stopping from it, and consistent with the lights the
    // scorer judges by (amber is not red to the scorer, so it derives green).
    use diffrefiner::SignalState as S;
    let red = share(&|x| x.signal.state == S::Red);
    let known = share(&|x| x.signal.state != S::Unknown);
    println!("signal known {known:.3} red {red:.3}");
    assert!(red >= 0.03 && known >= 0.08, "red {red} known {known}");
    for (i, x) in f.iter().enumerate() {
        if x.signal.state == S::Unknown {
            continue;
        }
        let want = if x.signal.state == S::Amber {
            S::Green
        } else {
            x.signal.state
        };
        assert_eq!(
            x.derived.state, want,
            "scene {i}: {:?} vs {:?}",
            x.signal, x.derived
        );
        assert!(
            (x.derived.stop_distance_m - x.signal.stop_distance_m).abs() < 1.0,
            "scene {i}: {:?} vs {:?}",
            x.signal,
            x.derived
        );
    }
    // Every stratum the reports split by (junction within 30 m × speed
    // band) is well represented in training.
    for st in crate::scorer::strata::Stratum::ALL {
        let n = share(&|x| x.stratum == st);
        println!("{}: {n:.3}", st.name());
        assert!(n >= 0.05, "stratum {} has {n}", st.name());
    }
}
