//! The plan entry point on the shipped weights with arbitrary inputs: raster
//! bytes, ego values (any f32 bit patterns), command, signal state and stop
//! distance, DDIM steps and raster length. Never a panic; a plan is finite and in range.
#![no_main]

use diffrefiner::config::RASTER_LEN;
use diffrefiner::{plan, Command, EgoStatus, Model, PlanOptions, Signal, SignalState, Workspace};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

static WEIGHTS: &[u8] = diffrefiner::aligned_bytes!("../../weights/diffrefiner-f32.bin");

fn model() -> &'static Model<'static> {
    static M: OnceLock<Model<'static>> = OnceLock::new();
    M.get_or_init(|| Model::from_bytes(WEIGHTS).expect("shipped weights load"))
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 23 {
        return;
    }
    let f = |i: usize| f32::from_le_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
    let ego = EgoStatus {
        velocity: [f(0), f(4)],
        acceleration: [f(8), f(12)],
        command: [
            Command::Left,
            Command::Straight,
            Command::Right,
            Command::Unknown,
        ][usize::from(data[16] & 3)],
        signal: Signal {
            state: SignalState::ALL[usize::from((data[16] >> 2) & 3)],
            stop_distance_m: f(19),
        },
    };
    let steps = usize::from(data[17] % 8);
    // Raster: the rest of the input tiled to RASTER_LEN, or cut short when
    // the flag byte says so (a wrong length must be an error).
    let rest = &data[23..];
    let len = if data[18] & 0x80 != 0 {
        rest.len().min(RASTER_LEN)
    } else {
        RASTER_LEN
    };
    let raster: Vec<u8> = (0..len)
        .map(|i| rest.get(i % rest.len().max(1)).copied().unwrap_or(0))
        .collect();
    thread_local! {
        static WS: std::cell::RefCell<Box<Workspace>> = std::cell::RefCell::new(Box::new(Workspace::new()));
    }
    WS.with(|ws| {
        let mut ws = ws.borrow_mut();
        if let Ok(p) = plan(
            model(),
            &mut ws,
            &raster,
            &ego,
            &PlanOptions { ddim_steps: steps },
        ) {
            assert!((1..=5).contains(&steps) && len == RASTER_LEN && ego.validate().is_ok());
            assert!(p.selected < p.candidates.len());
            for c in &p.candidates {
                for q in &c.poses {
                    assert!(
                        q.x.is_finite() && q.y.is_finite() && q.heading.is_finite(),
                        "{q:?}"
                    );
                }
            }
            assert!(p.scores.iter().all(|s| s.is_finite()));
        }
    });
});
