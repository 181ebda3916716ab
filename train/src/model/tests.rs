use super::cost::network_cost;
use super::loss::{losses, LossWeights, Targets};
use super::*;
use crate::fmath::DetMath;
use crate::labels::AgentBox;
use candle_core::{DType, Device, Tensor};
use diffrefiner::config::{
    DDIM_MAX_STEPS, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES, NUM_SEM_CLASSES, SEG_H, SEG_W,
};
use diffrefiner::AgentClass;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A fan of 20 constant-speed, constant-yaw-rate anchors (k-means comes later).
pub(crate) fn test_anchors() -> Tensor {
    let mut v = Vec::with_capacity(NUM_ANCHORS * TRAJ_POSES * 2);
    for k in 0..NUM_ANCHORS {
        let speed = 1.0 + (k % 5) as f32 * 3.0;
        let yaw_rate = ((k / 5) as f32 - 1.5) * 0.15;
        for i in 1..=TRAJ_POSES {
            let t = i as f32 * 0.5;
            let (x, y) = if yaw_rate.abs() < 1e-6 {
                (speed * t, 0.0)
            } else {
                let r = speed / yaw_rate;
                (r * (yaw_rate * t).dsin(), r * (1.0 - (yaw_rate * t).dcos()))
            };
            v.extend([x, y]);
        }
    }
    Tensor::from_vec(v, (NUM_ANCHORS, TRAJ_POSES, 2), &Device::Cpu).unwrap()
}

fn random_inputs(b: usize, seed: u64) -> (Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let bytes: Vec<u8> = (0..b * RASTER_CHANNELS * RASTER_H * RASTER_W)
        .map(|_| if rng.gen_bool(0.2) { rng.gen() } else { 0 })
        .collect();
    let raster = raster_tensor(&bytes, &Device::Cpu).unwrap();
    let ego: Vec<f32> = (0..b)
        .flat_map(|i| {
            let mut f = [0f32; EGO_STATUS_LEN];
            f[0] = 2.0 + 5.0 * i as f32;
            f[2] = 0.3;
            f[4 + i % 4] = 1.0;
            // Every other sample with a signal (one of red, amber, green).
            if i % 2 == 1 {
                f[8 + i % 3] = 1.0;
                f[11] = 20.0;
            }
            f
        })
        .collect();
    (
        raster,
        Tensor::from_vec(ego, (b, EGO_STATUS_LEN), &Device::Cpu).unwrap(),
    )
}

fn train_mode(b: usize, seed: u64) -> RefineMode {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Box–Muller standard normals from the seeded stream.
    let noise: Vec<f32> = (0..b * NUM_ANCHORS * TRAJ_POSES * 2)
        .map(|_| {
            let (u1, u2): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
            (-2.0 * u1.dln()).sqrt() * (core::f32::consts::TAU * u2).dcos()
        })
        .collect();
    let timesteps = (0..b)
        .map(|_| rng.gen_range(0..diffrefiner::config::DDIM_TRUNC_STEPS))
        .collect();
    RefineMode::Train {
        timesteps,
        noise: Tensor::from_vec(noise, (b, NUM_ANCHORS, TRAJ_POSES, 2), &Device::Cpu).unwrap(),
    }
}

#[test]
fn output_shapes() {
    let net = DiffRefiner::new(1).unwrap();
    let (raster, ego) = random_inputs(2, 5);
    let anchors = test_anchors();
    for mode in [
        RefineMode::Sample { steps: 1 },
        RefineMode::Sample { steps: 3 },
        train_mode(2, 9),
    ] {
        let o = net.forward(&raster, &ego, &anchors, &mode).unwrap();
        assert_eq!(o.seg_logits.dims(), [2, NUM_SEM_CLASSES, SEG_H, SEG_W]);
        assert_eq!(
            o.agent_boxes.dims(),
            [2, NUM_AGENT_QUERIES, diffrefiner::config::AGENT_BOX_LEN]
        );
        assert_eq!(
            o.agent_logits.dims(),
            [2, NUM_AGENT_QUERIES, NUM_AGENT_CLASSES]
        );
        assert_eq!(o.planning_token.dims(), [2, 64]);
        assert_eq!(o.f_bev.dims(), [2, 64, 16, 16]);
        assert_eq!(o.proposals.dims(), [2, NUM_ANCHORS, TRAJ_POSES, 3]);
        assert_eq!(o.proposal_scores.dims(), [2, NUM_ANCHORS]);
        assert_eq!(o.refined.dims(), [2, NUM_ANCHORS, TRAJ_POSES, 3]);
        assert_eq!(o.refined_scores.dims(), [2, NUM_ANCHORS]);
        assert_eq!(o.plan_index().unwrap().len(), 2);
        // Box ranges from the tanh heads.
        let bx = o.agent_boxes.to_vec3::<f32>().unwrap();
        assert!(bx.iter().flatten().all(|b| b[0].abs() <= 32.0
            && b[1].abs() <= 32.0
            && b[2].abs() <= std::f32::consts::PI + 1e-6));
        let r = o.refined.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(r.iter().all(|v| v.is_finite()));
    }
    // Proposals start near the anchors (small offset-head init).
    let o = net
        .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: 1 })
        .unwrap();
    let d = (o
        .proposals
        .narrow(3, 0, 2)
        .unwrap()
        .broadcast_sub(&anchors.unsqueeze(0).unwrap())
        .unwrap())
    .abs()
    .unwrap()
    .max_keepdim(3)
    .unwrap()
    .flatten_all()
    .unwrap()
    .max(0)
    .unwrap()
    .to_scalar::<f32>()
    .unwrap();
    assert!(d < 2.0, "initial proposal offset {d}");
    assert!(net
        .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: 0 })
        .is_err());
    assert!(net
        .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: 6 })
        .is_err());
}

/// Stage 3's unrolled chain is inference's chain: unnoised starts give the
/// Sample outputs pass for pass; a noised start differs, and only in the
/// elements that were noised.
#[test]
fn unrolled_chain_is_the_inference_chain() {
    let net = DiffRefiner::new(4).unwrap();
    let (raster, ego) = random_inputs(2, 8);
    let anchors = test_anchors();
    let noise = match train_mode(2, 3) {
        RefineMode::Train { noise, .. } => noise,
        _ => unreachable!(),
    };
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for steps in [1, 3] {
        let s = net
            .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps })
            .unwrap();
        let unrolled = |noised: Vec<bool>| {
            net.forward(
                &raster,
                &ego,
                &anchors,
                &RefineMode::Unrolled {
                    steps,
                    noise: noise.clone(),
                    noised,
                },
            )
            .unwrap()
        };
        let u = unrolled(vec![false, false]);
        assert_eq!(s.passes.len(), steps);
        assert_eq!(u.passes.len(), steps);
        for ((a, sa), (b, sb)) in s.passes.iter().zip(&u.passes) {
            assert_eq!(flat(a), flat(b));
            assert_eq!(flat(sa), flat(sb));
        }
        assert_eq!(flat(&s.refined), flat(&u.refined));
        let n = unrolled(vec![false, true]);
        let (r0, n0) = (
            flat(&s.refined.get(0).unwrap()),
            flat(&n.refined.get(0).unwrap()),
        );
        let (r1, n1) = (
            flat(&s.refined.get(1).unwrap()),
            flat(&n.refined.get(1).unwrap()),
        );
        assert_eq!(r0, n0);
        assert_ne!(r1, n1);
    }
    let bad = RefineMode::Unrolled {
        steps: 2,
        noise,
        noised: vec![true],
    };
    assert!(net.forward(&raster, &ego, &anchors, &bad).is_err());
}

#[test]
fn forward_is_deterministic() {
    let (raster, ego) = random_inputs(1, 3);
    let anchors = test_anchors();
    let run = || {
        let net = DiffRefiner::new(7).unwrap();
        let o = net
            .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: 2 })
            .unwrap();
        let mut v = o.refined.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v.extend(
            o.refined_scores
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        v.extend(
            o.seg_logits
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        v.into_iter().map(f32::to_bits).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn seeded_init_is_reproducible_and_named() {
    let a = DiffRefiner::new(42).unwrap();
    let b = DiffRefiner::new(42).unwrap();
    let c = DiffRefiner::new(43).unwrap();
    let names = a.param_names().unwrap();
    assert_eq!(names, b.param_names().unwrap());
    for n in [
        "perception.encoder.conv1.weight",
        "perception.decoder.layer1.cross_attn.attn.k.weight",
        "proposal.reg_head.fc2.bias",
        "refiner.fgsim_agents.deform.offsets.weight",
        "refiner.time_mod.weight",
    ] {
        assert!(names.iter().any(|x| x == n), "missing {n}");
    }
    let get = |m: &DiffRefiner, n: &str| {
        let d = m.varmap().data().lock().unwrap();
        d[n].as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let mut differ = 0;
    for n in &names {
        assert_eq!(get(&a, n), get(&b, n), "{n}");
        let (x, z) = (get(&a, n), get(&c, n));
        if x != z {
            differ += 1;
        } else {
            // Only constant-initialised tensors (biases, LayerNorm) may coincide.
            assert!(x.iter().all(|v| *v == x[0]), "{n} equal across seeds");
        }
    }
    assert!(differ > names.len() / 3);
    // Kaiming bound of conv1: √(6 / (2·9)).
    let w = get(&a, "perception.encoder.conv1.weight");
    let bound = (6.0f32 / 18.0).sqrt();
    assert!(w.iter().all(|v| v.abs() <= bound) && w.iter().any(|v| v.abs() > 0.8 * bound));
}

#[test]
fn cost_within_budgets() {
    let c = network_cost();
    let net = DiffRefiner::new(0).unwrap();
    // The formula and the real parameter set agree (independent counts).
    assert_eq!(c.params(), net.num_params());
    println!("stage            params       MACs");
    for (name, s) in [
        ("encoder", c.encoder),
        ("seg head", c.seg_head),
        ("ego encoder", c.ego_encoder),
        ("decoder", c.decoder),
        ("det head", c.det_head),
        ("proposal", c.proposal),
        ("refiner/step", c.refiner_step),
    ] {
        println!("{name:<14} {:>8} {:>10}", s.params, s.macs);
    }
    println!(
        "total params {}  MACs 1 step {}  5 steps {}",
        c.params(),
        c.macs(1),
        c.macs(5)
    );
    assert!(c.params() <= 1 << 20, "int8 weights exceed 1 MiB");
    assert!(c.macs(1) <= 40_000_000, "MACs per plan {}", c.macs(1));
}

/// The cost table of docs/ARCHITECTURE.md ("The network"), stage by stage:
/// (params, MACs). A change of the network's shapes must update the doc too.
const COST_TABLE: [(&str, usize, usize); 7] = [
    ("encoder", 60_368, 20_054_016),
    ("seg head", 805, 802_816),
    ("ego encoder", 832, 768),
    ("decoder", 117_952, 6_775_040),
    ("det head", 4_745, 74_752),
    ("proposal", 59_865, 1_197_824),
    ("refiner/step", 180_825, 3_771_648),
];

#[test]
fn cost_figures_are_pinned() {
    let c = network_cost();
    let got = [
        c.encoder,
        c.seg_head,
        c.ego_encoder,
        c.decoder,
        c.det_head,
        c.proposal,
        c.refiner_step,
    ];
    for ((name, params, macs), g) in COST_TABLE.into_iter().zip(got) {
        assert_eq!((g.params, g.macs), (params, macs), "{name}");
    }
    assert_eq!(c.params(), 425_392);
    assert_eq!(c.perception().macs, 27_707_392);
    assert_eq!(c.macs(1), 32_676_864);
    assert_eq!(c.macs(5), 47_763_456);
}

/// The first number of a table cell, its digit groups separated by spaces
/// ("**425 262** (≈ 415 KiB int8)" → 425262).
fn first_number(cell: &str) -> Option<usize> {
    let start = cell.find(|c: char| c.is_ascii_digit())?;
    let digits: String = cell[start..]
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == ' ')
        .filter(char::is_ascii_digit)
        .collect();
    digits.parse().ok()
}

#[test]
fn cost_table_matches_architecture_doc() {
    let doc = include_str!("../../../docs/ARCHITECTURE.md");
    // Rows of the table "| stage | component | shape | params | MACs |".
    let rows: Vec<(usize, usize)> = doc
        .lines()
        .skip_while(|l| !l.starts_with("| stage | component | shape | params | MACs |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').collect();
            assert_eq!(cells.len(), 7, "row {l}");
            let n = |i: usize| first_number(cells[i]).unwrap_or_else(|| panic!("row {l}"));
            (n(4), n(5))
        })
        .collect();
    let c = network_cost();
    let mut want: Vec<(usize, usize)> = COST_TABLE.iter().map(|&(_, p, m)| (p, m)).collect();
    want.push((c.params(), c.macs(1)));
    assert_eq!(rows, want, "docs/ARCHITECTURE.md's cost table");
    let total = doc
        .lines()
        .find(|l| l.starts_with("| **total**"))
        .expect("total row");
    assert!(
        total.contains(&format!("({} with {})", "47 763 456", DDIM_MAX_STEPS)),
        "5-step MACs in {total}"
    );
    assert_eq!(c.macs(DDIM_MAX_STEPS), 47_763_456);
}

fn targets_for(b: usize, seed: u64) -> (Tensor, Vec<Vec<u8>>, Vec<Vec<AgentBox>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut traj = Vec::new();
    for i in 0..b {
        let v = 4.0 + 4.0 * i as f32;
        let curv = if i % 2 == 0 { 0.02 } else { -0.03 };
        for k in 1..=TRAJ_POSES {
            let s = v * k as f32 * 0.5;
            traj.extend([s, 0.5 * curv * s * s, curv * s]);
        }
    }
    let seg = (0..b)
        .map(|_| {
            (0..SEG_H * SEG_W)
                .map(|c| {
                    if (c % SEG_W) / 20 == 1 {
                        1
                    } else {
                        rng.gen_range(0..7)
                    }
                })
                .collect()
        })
        .collect();
    let boxes = (0..b)
        .map(|i| {
            (0..3 + i)
                .map(|j| AgentBox {
                    x: 10.0 * j as f32 - 5.0,
                    y: 4.0 * i as f32 - 3.0,
                    heading: 0.1 * j as f32,
                    length: 4.5,
                    width: 1.9,
                    speed: 2.0 * j as f32,
                    class: if j == 2 {
                        AgentClass::Pedestrian
                    } else {
                        AgentClass::Vehicle
                    },
                })
                .collect()
        })
        .collect();
    (
        Tensor::from_vec(traj, (b, TRAJ_POSES, 3), &Device::Cpu).unwrap(),
        seg,
        boxes,
    )
}

#[test]
fn losses_are_finite_and_matching_is_greedy() {
    let net = DiffRefiner::new(3).unwrap();
    let (raster, ego) = random_inputs(2, 1);
    let anchors = test_anchors();
    let o = net
        .forward(&raster, &ego, &anchors, &train_mode(2, 2))
        .unwrap();
    let (traj, seg, boxes) = targets_for(2, 4);
    let l = losses(
        &o,
        &anchors,
        &Targets {
            traj: &traj,
            seg: &seg,
            boxes: &boxes,
        },
        &LossWeights::default(),
    )
    .unwrap();
    let s = |t: &Tensor| t.to_dtype(DType::F32).unwrap().to_scalar::<f32>().unwrap();
    for t in [
        &l.total,
        &l.proposal_reg,
        &l.proposal_cls,
        &l.refine_reg,
        &l.refine_cls,
        &l.seg,
        &l.agent_cls,
        &l.agent_box,
    ] {
        assert!(s(t).is_finite() && s(t) >= 0.0);
    }
    // Random init over 7 classes: CE near ln 7.
    assert!((s(&l.seg) - 7f32.dln()).abs() < 1.0, "seg CE {}", s(&l.seg));
    // Greedy matching: every GT matched once while queries suffice.
    let m = loss::match_agents(&o.agent_boxes, &boxes).unwrap();
    for (mi, gts) in m.iter().zip(&boxes) {
        let mut got: Vec<usize> = mi.iter().flatten().copied().collect();
        got.sort();
        assert_eq!(got, (0..gts.len()).collect::<Vec<_>>());
    }
    // A hand case: the cheapest pair is taken first, then the next free one.
    let pred = Tensor::new(
        &[[[0f32, 0., 0., 0., 0., 0.], [9., 0., 0., 0., 0., 0.]]],
        &Device::Cpu,
    )
    .unwrap();
    let gt = vec![vec![
        AgentBox {
            x: 5.0,
            y: 0.0,
            heading: 0.0,
            length: 1.0,
            width: 1.0,
            speed: 0.0,
            class: AgentClass::Vehicle,
        },
        AgentBox {
            x: 8.0,
            y: 0.0,
            heading: 0.0,
            length: 1.0,
            width: 1.0,
            speed: 0.0,
            class: AgentClass::Vehicle,
        },
    ]];
    assert_eq!(
        loss::match_agents(&pred, &gt).unwrap(),
        vec![vec![Some(0), Some(1)]]
    );
}

/// 30 AdamW steps on 2 fixed samples reduce the total loss substantially.
#[test]
fn tiny_overfit() {
    let net = DiffRefiner::new(11).unwrap();
    let (raster, ego) = random_inputs(2, 21);
    let anchors = test_anchors();
    let (traj, seg, boxes) = targets_for(2, 22);
    let t = Targets {
        traj: &traj,
        seg: &seg,
        boxes: &boxes,
    };
    let params = candle_nn::ParamsAdamW {
        lr: 3e-3,
        weight_decay: 0.0,
        ..Default::default()
    };
    // AdamW updates each variable independently, so the VarMap's order is irrelevant.
    let mut opt =
        <candle_nn::AdamW as candle_nn::Optimizer>::new(net.varmap().all_vars(), params).unwrap();
    let mut first = None;
    let mut last = 0f32;
    for step in 0..30u64 {
        let o = net
            .forward(&raster, &ego, &anchors, &train_mode(2, 100 + step))
            .unwrap();
        let l = losses(&o, &anchors, &t, &LossWeights::default()).unwrap();
        last = l.total.to_scalar::<f32>().unwrap();
        first.get_or_insert(last);
        candle_nn::Optimizer::backward_step(&mut opt, &l.total).unwrap();
    }
    let first = first.unwrap();
    println!("overfit: total loss {first} -> {last}");
    assert!(last < 0.5 * first, "loss {first} -> {last}");
}

/// Timing (not a test of speed): `cargo test -p diffrefiner-train --release model::tests::timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn timing() {
    let net = DiffRefiner::new(1).unwrap();
    let anchors = test_anchors();
    let (r1, e1) = random_inputs(1, 1);
    let mode = RefineMode::Sample { steps: 1 };
    net.forward(&r1, &e1, &anchors, &mode).unwrap();
    let n = 10;
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        net.forward(&r1, &e1, &anchors, &mode).unwrap();
    }
    println!(
        "forward B=1, 1 DDIM step: {:.2} ms",
        t0.elapsed().as_secs_f64() * 1e3 / n as f64
    );
    let (r8, e8) = random_inputs(8, 2);
    // Bit-pattern digest of B = 8 outputs, to compare runs with different
    // RAYON_NUM_THREADS (thread-count independence).
    let o = net.forward(&r8, &e8, &anchors, &mode).unwrap();
    let mut bits = o.refined.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    bits.extend(
        o.seg_logits
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
    );
    let digest = bits.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
        (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01b3)
    });
    println!("output digest B=8: {digest:016x}");
    let (traj, seg, boxes) = targets_for(8, 3);
    let t = Targets {
        traj: &traj,
        seg: &seg,
        boxes: &boxes,
    };
    let mut opt = <candle_nn::AdamW as candle_nn::Optimizer>::new(
        net.varmap().all_vars(),
        Default::default(),
    )
    .unwrap();
    let n = 5;
    let mut el = 0.0;
    for i in 0..n + 1 {
        let t0 = std::time::Instant::now();
        let o = net.forward(&r8, &e8, &anchors, &train_mode(8, i)).unwrap();
        let l = losses(&o, &anchors, &t, &LossWeights::default()).unwrap();
        candle_nn::Optimizer::backward_step(&mut opt, &l.total).unwrap();
        if i > 0 {
            el += t0.elapsed().as_secs_f64();
        }
    }
    let per = el / n as f64;
    println!(
        "forward+backward+AdamW B=8: {:.1} ms  ({:.1} samples/s)",
        per * 1e3,
        8.0 / per
    );
}

/// Where the training step's time goes (diagnostic, ignored).
#[test]
#[ignore]
fn timing_breakdown() {
    let net = DiffRefiner::new(1).unwrap();
    let anchors = test_anchors();
    let (r8, e8) = random_inputs(8, 2);
    let time = |what: &str, f: &dyn Fn()| {
        f();
        let t0 = std::time::Instant::now();
        for _ in 0..3 {
            f();
        }
        println!("{what}: {:.1} ms", t0.elapsed().as_secs_f64() * 1e3 / 3.0);
    };
    time("forward B=8 train", &|| {
        net.forward(&r8, &e8, &anchors, &train_mode(8, 1)).unwrap();
    });
    time("encoder fwd+bwd B=8", &|| {
        let p = net.perception.forward(&r8, &e8).unwrap();
        p.f_bev.sum_all().unwrap().backward().unwrap();
    });
    time("perception fwd+bwd B=8", &|| {
        let p = net.perception.forward(&r8, &e8).unwrap();
        (p.seg_logits.sum_all().unwrap() + p.planning_token.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
    time("all fwd+bwd B=8", &|| {
        let o = net.forward(&r8, &e8, &anchors, &train_mode(8, 1)).unwrap();
        (o.refined.sum_all().unwrap() + o.seg_logits.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
}

#[test]
fn checkpoint_round_trip_by_name() {
    let a = DiffRefiner::new(5).unwrap();
    let mut b = DiffRefiner::new(6).unwrap();
    let path = std::env::temp_dir().join(format!(
        "diffrefiner-model-test-{}.safetensors",
        std::process::id()
    ));
    a.varmap().save(&path).unwrap();
    b.load(&path).unwrap();
    std::fs::remove_file(&path).unwrap();
    let (raster, ego) = random_inputs(1, 8);
    let anchors = test_anchors();
    let mode = RefineMode::Sample { steps: 1 };
    let oa = a
        .forward(&raster, &ego, &anchors, &mode)
        .unwrap()
        .refined
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let ob = b
        .forward(&raster, &ego, &anchors, &mode)
        .unwrap()
        .refined
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(oa, ob);
}

/// docs/CHECKPOINT.md lists every parameter with its shape (for ports of
/// the architecture): the list must be exactly the network's.
#[test]
fn checkpoint_doc_lists_every_parameter() {
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/CHECKPOINT.md"
    ))
    .unwrap();
    let mut listed: Vec<(String, Vec<usize>)> = doc
        .lines()
        .filter_map(|l| {
            let (name, shape) = l.split_once(char::is_whitespace)?;
            let shape = shape.trim();
            if !name.contains('.') || !shape.starts_with('[') || !shape.ends_with(']') {
                return None;
            }
            let dims = shape[1..shape.len() - 1]
                .split(',')
                .map(|d| d.trim().parse::<usize>())
                .collect::<std::result::Result<Vec<_>, _>>()
                .ok()?;
            Some((name.to_string(), dims))
        })
        .collect();
    listed.sort();
    let net = DiffRefiner::new(0).unwrap();
    let data = net.varmap().data().lock().unwrap();
    let mut actual: Vec<(String, Vec<usize>)> = data
        .iter()
        .map(|(n, v)| (n.clone(), v.dims().to_vec()))
        .collect();
    actual.sort();
    assert_eq!(listed, actual, "docs/CHECKPOINT.md is out of date");
}
