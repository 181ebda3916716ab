//! The JSON scene format (`docs/SCENE_FORMAT.md`): export, import, validation.
//!
//! Parsing goes through `serde_path_to_error`, so a malformed file yields an
//! error naming the field path (`agents[2].states[5].heading: invalid type…`);
//! a well-formed file is then validated semantically with the same kind of
//! field-named errors. Nothing here panics on bad input.

use crate::geom::P2;
use crate::world::{self, Scene, SCENE_FORMAT_VERSION};
use diffrefiner::config::SIM_STATES;
use diffrefiner::types::{SIGNAL_MAX_DISTANCE_M, SIGNAL_MIN_DISTANCE_M};
use std::collections::BTreeSet;
use std::fmt;

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// Split of the generated scene.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Index of the generated scene.
    #[arg(long, default_value_t = 0)]
    pub index: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output JSON file.
    #[arg(long)]
    pub out: std::path::PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct ImportArgs {
    /// JSON scene file to read.
    pub file: std::path::PathBuf,
    /// Write the validated scene back out here.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
}

/// A scene file that cannot be used: `path` names the field (`.`-separated,
/// `[i]` for array elements; empty for the document itself).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneError {
    pub path: String,
    pub message: String,
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() || self.path == "." {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", self.path, self.message)
        }
    }
}

impl std::error::Error for SceneError {}

fn err(path: impl Into<String>, message: impl Into<String>) -> SceneError {
    SceneError {
        path: path.into(),
        message: message.into(),
    }
}

/// Which frames of a scene file give `ego.signal` (serde's default cannot
/// tell an absent field from an unknown signal). Every other field is
/// ignored: the full parse has checked them already.
#[derive(serde::Deserialize)]
struct SignalPresence {
    ego: EgoPresence,
    #[serde(default)]
    next_frame: Option<Box<SignalPresence>>,
}

#[derive(serde::Deserialize)]
struct EgoPresence {
    #[serde(default)]
    signal: Option<serde::de::IgnoredAny>,
}

/// Parses and validates a scene from JSON text. An `ego.signal` the file
/// does not give is derived from its traffic lights and route
/// ([`world::derive_signal`]), in each frame.
pub fn parse_scene(text: &str) -> Result<Scene, SceneError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let mut scene: Scene = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| err(e.path().to_string(), e.inner().to_string()))?;
    de.end().map_err(|e| err("", e.to_string()))?;
    let given: SignalPresence = serde_json::from_str(text).map_err(|e| err("", e.to_string()))?;
    if given.ego.signal.is_none() {
        scene.ego.signal = world::derive_signal(&scene);
    }
    if let (Some(next), Some(g)) = (scene.next_frame.as_deref_mut(), given.next_frame) {
        if g.ego.signal.is_none() {
            next.ego.signal = world::derive_signal(next);
        }
    }
    validate(&scene)?;
    Ok(scene)
}

/// Reads and validates a JSON scene file; errors name the offending field.
pub fn read_scene(path: &std::path::Path) -> anyhow::Result<crate::world::Scene> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    parse_scene(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The `*.json` files named by `paths`: files as given, directories
/// expanded to their `*.json` files in name order. Errors when none is found.
pub fn json_files(paths: &[std::path::PathBuf]) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut files: Vec<std::path::PathBuf> = std::fs::read_dir(p)
                .map_err(|e| anyhow::anyhow!("reading directory {}: {e}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && f.extension().is_some_and(|x| x == "json"))
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    anyhow::ensure!(!out.is_empty(), "no JSON files found in {paths:?}");
    Ok(out)
}

/// The scene as pretty JSON (field order = the data model's declaration
/// order, so the same scene always gives the same bytes), with a final newline.
pub fn scene_to_json(scene: &Scene) -> String {
    // Serialising plain data with string keys cannot fail.
    let mut s = serde_json::to_string_pretty(scene).unwrap_or_default();
    s.push('\n');
    s
}

/// Writes `scene` as pretty JSON.
pub fn write_scene(path: &std::path::Path, scene: &Scene) -> anyhow::Result<()> {
    std::fs::write(path, scene_to_json(scene))
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

// ---------------------------------------------------------------- validation

fn finite(path: &str, v: f32) -> Result<(), SceneError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(err(path, format!("must be finite, got {v}")))
    }
}

/// Largest magnitude of a coordinate (x or y of any point, pose or agent
/// state), metres. Scenes are local to the ego; the bound keeps every
/// geometric computation in range (f32 keeps 1 cm steps up to it) and
/// rejects nonsense such as a polyline from −1e38 to 1e38.
pub const MAX_COORD: f32 = 1.0e5;
/// Largest box size (ego and agent length/width) and lane width, metres.
pub const MAX_SIZE: f32 = 1.0e3;

fn positive(path: &str, v: f32) -> Result<(), SceneError> {
    finite(path, v)?;
    if v <= 0.0 {
        return Err(err(path, format!("must be > 0, got {v}")));
    }
    if v > MAX_SIZE {
        return Err(err(
            path,
            format!("must be at most {MAX_SIZE} m, got {v:e}"),
        ));
    }
    Ok(())
}

/// A finite coordinate within ±[`MAX_COORD`].
fn coord(path: &str, v: f32) -> Result<(), SceneError> {
    finite(path, v)?;
    if v.abs() <= MAX_COORD {
        Ok(())
    } else {
        Err(err(
            path,
            format!("must be within ±{MAX_COORD} m of the ego, got {v:e}"),
        ))
    }
}

fn points(path: &str, pts: &[P2], min: usize) -> Result<(), SceneError> {
    if pts.len() < min {
        return Err(err(
            path,
            format!("needs at least {min} vertices, got {}", pts.len()),
        ));
    }
    for (i, p) in pts.iter().enumerate() {
        coord(&format!("{path}[{i}][0]"), p[0])?;
        coord(&format!("{path}[{i}][1]"), p[1])?;
    }
    Ok(())
}

/// Semantic validation of a parsed scene and its `next_frame` (one level
/// only; iterative, no recursion).
pub fn validate(scene: &Scene) -> Result<(), SceneError> {
    let mut frames: Vec<(&Scene, String)> = vec![(scene, String::new())];
    if let Some(next) = &scene.next_frame {
        if next.next_frame.is_some() {
            return Err(err(
                "next_frame.next_frame",
                "a next_frame must not have its own next_frame",
            ));
        }
        frames.push((next, "next_frame.".into()));
    }
    for (s, pre) in frames {
        validate_frame(s, &pre)?;
    }
    Ok(())
}

fn validate_frame(s: &Scene, pre: &str) -> Result<(), SceneError> {
    if s.format_version != SCENE_FORMAT_VERSION {
        return Err(err(
            format!("{pre}format_version"),
            format!(
                "unsupported version {}, expected {SCENE_FORMAT_VERSION}",
                s.format_version
            ),
        ));
    }
    for (i, v) in s.ego.velocity.iter().chain(&s.ego.acceleration).enumerate() {
        let field = if i < 2 {
            format!("velocity[{i}]")
        } else {
            format!("acceleration[{}]", i - 2)
        };
        finite(&format!("{pre}ego.{field}"), *v)?;
    }
    positive(&format!("{pre}ego.length"), s.ego.length)?;
    positive(&format!("{pre}ego.width"), s.ego.width)?;
    // An unknown signal's distance is ignored (the planner never sees it).
    if s.ego.signal.state != diffrefiner::SignalState::Unknown {
        let p = format!("{pre}ego.signal.stop_distance_m");
        let d = s.ego.signal.stop_distance_m;
        finite(&p, d)?;
        if !(SIGNAL_MIN_DISTANCE_M..=SIGNAL_MAX_DISTANCE_M).contains(&d) {
            return Err(err(
                p,
                format!(
                    "must be within [{SIGNAL_MIN_DISTANCE_M}, {SIGNAL_MAX_DISTANCE_M}] m for a known signal, got {d:e}"
                ),
            ));
        }
    }

    let mut ids = BTreeSet::new();
    for (i, lane) in s.map.lanes.iter().enumerate() {
        let p = format!("{pre}map.lanes[{i}]");
        points(&format!("{p}.centerline"), &lane.centerline, 2)?;
        positive(&format!("{p}.width"), lane.width)?;
        if !ids.insert(lane.id) {
            return Err(err(
                format!("{p}.id"),
                format!("duplicate lane id {}", lane.id),
            ));
        }
    }
    for (i, lane) in s.map.lanes.iter().enumerate() {
        for (j, succ) in lane.successors.iter().enumerate() {
            if !ids.contains(succ) {
                return Err(err(
                    format!("{pre}map.lanes[{i}].successors[{j}]"),
                    format!("unknown lane id {succ}"),
                ));
            }
        }
    }
    for (i, a) in s.map.areas.iter().enumerate() {
        points(&format!("{pre}map.areas[{i}].polygon"), &a.polygon, 3)?;
    }
    for (i, m) in s.map.markings.iter().enumerate() {
        points(&format!("{pre}map.markings[{i}].points"), &m.points, 2)?;
    }

    let mut agent_ids = BTreeSet::new();
    for (i, a) in s.agents.iter().enumerate() {
        let p = format!("{pre}agents[{i}]");
        if !agent_ids.insert(a.id) {
            return Err(err(
                format!("{p}.id"),
                format!("duplicate agent id {}", a.id),
            ));
        }
        positive(&format!("{p}.length"), a.length)?;
        positive(&format!("{p}.width"), a.width)?;
        if a.states.len() != SIM_STATES {
            return Err(err(
                format!("{p}.states"),
                format!(
                    "needs exactly {SIM_STATES} states (10 Hz, 0..4 s), got {}",
                    a.states.len()
                ),
            ));
        }
        for (k, st) in a.states.iter().enumerate() {
            coord(&format!("{p}.states[{k}].x"), st.x)?;
            coord(&format!("{p}.states[{k}].y"), st.y)?;
            finite(&format!("{p}.states[{k}].heading"), st.heading)?;
            finite(&format!("{p}.states[{k}].speed"), st.speed)?;
        }
    }

    for (i, tl) in s.traffic_lights.iter().enumerate() {
        let p = format!("{pre}traffic_lights[{i}]");
        if !ids.contains(&tl.lane_id) {
            return Err(err(
                format!("{p}.lane_id"),
                format!("unknown lane id {}", tl.lane_id),
            ));
        }
        points(&format!("{p}.stop_polygon"), &tl.stop_polygon, 3)?;
        if tl.red.len() != SIM_STATES {
            return Err(err(
                format!("{p}.red"),
                format!("needs exactly {SIM_STATES} entries, got {}", tl.red.len()),
            ));
        }
    }

    points(&format!("{pre}route"), &s.route, 2)?;
    for (k, pose) in s.expert.poses.iter().enumerate() {
        let p = format!("{pre}expert.poses[{k}]");
        coord(&format!("{p}.x"), pose.x)?;
        coord(&format!("{p}.y"), pose.y)?;
        finite(&format!("{p}.heading"), pose.heading)?;
    }
    Ok(())
}

// ---------------------------------------------------------------- commands

pub fn export_cmd(args: &ExportArgs) -> anyhow::Result<()> {
    let scene = world::generate(args.split, args.seed, args.index);
    // Never write a file the importer would reject.
    validate(&scene).map_err(|e| anyhow::anyhow!("generated scene is invalid: {e}"))?;
    write_scene(&args.out, &scene)?;
    println!("wrote {} ({})", args.out.display(), scene.name);
    Ok(())
}

/// One-line summary of a scene (what `import-json` prints).
pub fn summary(scene: &Scene) -> String {
    let count = |k: world::AgentKind| scene.agents.iter().filter(|a| a.kind == k).count();
    format!(
        "{}: {} lanes, {} areas, {} markings, {} agents ({} vehicles, {} pedestrians, {} bicycles, {} static), {} traffic lights, command {:?}, signal {:?} at {:.1} m, ego speed {:.1} m/s, next_frame {}",
        scene.name,
        scene.map.lanes.len(),
        scene.map.areas.len(),
        scene.map.markings.len(),
        scene.agents.len(),
        count(world::AgentKind::Vehicle),
        count(world::AgentKind::Pedestrian),
        count(world::AgentKind::Bicycle),
        count(world::AgentKind::StaticObject),
        scene.traffic_lights.len(),
        scene.command,
        scene.ego.signal.state,
        scene.ego.signal.stop_distance_m,
        scene.ego.velocity[0],
        if scene.next_frame.is_some() { "yes" } else { "no" },
    )
}

pub fn import_cmd(args: &ImportArgs) -> anyhow::Result<()> {
    let scene = read_scene(&args.file)?;
    println!("{}", summary(&scene));
    if let Some(out) = &args.out {
        write_scene(out, &scene)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;

    fn rich_scene() -> Scene {
        let mut s = fixtures::occlusion_scene();
        // Values that do not have short decimal forms, to exercise f32 round trips.
        s.agents[0].states[3].heading = 0.1f32 + 0.2f32;
        s.agents[2].states[5].x = std::f32::consts::PI * 1e-3;
        s.ego.acceleration = [-0.333_333_34, 1e-7];
        s.map.lanes[0].successors = vec![1];
        s.traffic_lights.push(world::TrafficLight {
            lane_id: 0,
            stop_polygon: vec![[30.0, -1.75], [31.0, -1.75], [31.0, 1.75], [30.0, 1.75]],
            red: (0..SIM_STATES).map(|k| k < 20).collect(),
        });
        let mut next = s.clone();
        next.name.push_str("-next");
        next.expert.poses[0].y = 0.012_345_67;
        s.next_frame = Some(Box::new(next));
        s
    }

    #[test]
    fn export_import_export_is_byte_identical() {
        let scene = rich_scene();
        let a = scene_to_json(&scene);
        let back = parse_scene(&a).unwrap();
        assert_eq!(back, scene);
        assert_eq!(scene_to_json(&back), a);
        // Through files and the generator too.
        let dir = std::env::temp_dir().join(format!("diffrefiner-json-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let gen = world::generate(world::Split::Test, 0, 3);
        let (p1, p2) = (dir.join("a.json"), dir.join("b.json"));
        write_scene(&p1, &gen).unwrap();
        let read = read_scene(&p1).unwrap();
        assert_eq!(read, gen);
        write_scene(&p2, &read).unwrap();
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Parses `text`, expecting an error whose path mentions `field`.
    fn expect_err(text: &str, field: &str) -> SceneError {
        let e = parse_scene(text).expect_err("should be rejected");
        assert!(
            e.to_string().contains(field),
            "error {e:?} does not name {field}"
        );
        e
    }

    /// The rich scene as a JSON value, edited by `f`, as text.
    fn edited(f: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v: serde_json::Value = serde_json::from_str(&scene_to_json(&rich_scene())).unwrap();
        f(&mut v);
        serde_json::to_string(&v).unwrap()
    }

    #[test]
    fn malformed_syntax_and_types_name_the_field() {
        let good = scene_to_json(&rich_scene());
        // Truncated file: cut inside the agents array.
        let cut = &good[..good.find("\"agents\"").unwrap() + 200];
        let e = parse_scene(cut).unwrap_err();
        assert!(e.path.starts_with("agents"), "{e}");
        assert!(parse_scene("").is_err());
        assert!(parse_scene(&format!("{good} 1")).is_err(), "trailing data");
        // Wrong type.
        let e = expect_err(
            &edited(|v| v["agents"][2]["states"][5]["heading"] = "x".into()),
            "agents[2].states[5].heading",
        );
        assert!(e.message.contains("invalid type"), "{e}");
        // Missing field.
        expect_err(
            &edited(|v| drop(v["ego"].as_object_mut().unwrap().remove("width"))),
            "ego",
        );
        let e = expect_err(
            &edited(|v| {
                drop(
                    v["map"]["lanes"][1]
                        .as_object_mut()
                        .unwrap()
                        .remove("centerline"),
                )
            }),
            "map.lanes[1]",
        );
        assert!(e.message.contains("centerline"), "{e}");
        // Unknown field.
        let e = expect_err(
            &edited(|v| v["agents"][0]["colour"] = "red".into()),
            "agents[0]",
        );
        assert!(e.message.contains("colour"), "{e}");
        // Unknown enum value.
        expect_err(
            &edited(|v| v["agents"][1]["kind"] = "tram".into()),
            "agents[1].kind",
        );
        expect_err(&edited(|v| v["command"] = "backwards".into()), "command");
        // Wrong fixed length of the expert.
        expect_err(
            &edited(|v| drop(v["expert"]["poses"].as_array_mut().unwrap().pop())),
            "expert.poses",
        );
    }

    #[test]
    fn out_of_range_numbers_name_the_field() {
        // 1e400 overflows f32/f64: rejected while parsing, with its path.
        let text = scene_to_json(&rich_scene()).replacen("\"length\": 4.6", "\"length\": 1e400", 1);
        assert!(text.contains("1e400"));
        expect_err(&text, "ego.length");
        // 1e39 fits f64 but not f32: serde gives inf, the validator rejects it.
        let text = edited(|v| v["map"]["lanes"][2]["centerline"][1][0] = serde_json::json!(1e39));
        let e = parse_scene(&text).unwrap_err();
        assert!(e.path.starts_with("map.lanes[2].centerline"), "{e}");
    }

    #[test]
    fn semantic_errors_name_the_field() {
        expect_err(
            &edited(|v| v["format_version"] = 99.into()),
            "format_version",
        );
        expect_err(
            &edited(|v| drop(v["agents"][3]["states"].as_array_mut().unwrap().pop())),
            "agents[3].states",
        );
        expect_err(
            &edited(|v| v["agents"][1]["width"] = 0.0.into()),
            "agents[1].width",
        );
        expect_err(
            &edited(|v| v["map"]["lanes"][0]["width"] = (-1.0).into()),
            "map.lanes[0].width",
        );
        expect_err(
            &edited(|v| v["map"]["lanes"][3]["id"] = 0.into()),
            "map.lanes[3].id",
        );
        expect_err(
            &edited(|v| v["map"]["lanes"][0]["successors"] = serde_json::json!([1, 999])),
            "map.lanes[0].successors[1]",
        );
        expect_err(
            &edited(|v| v["map"]["lanes"][0]["centerline"] = serde_json::json!([[0.0, 0.0]])),
            "map.lanes[0].centerline",
        );
        expect_err(
            &edited(|v| {
                v["map"]["areas"][1]["polygon"] = serde_json::json!([[0.0, 0.0], [1.0, 0.0]])
            }),
            "map.areas[1].polygon",
        );
        expect_err(
            &edited(|v| v["map"]["markings"][0]["points"] = serde_json::json!([[0.0, 0.0]])),
            "map.markings[0].points",
        );
        expect_err(
            &edited(|v| v["traffic_lights"][0]["red"] = serde_json::json!([true])),
            "traffic_lights[0].red",
        );
        expect_err(
            &edited(|v| v["traffic_lights"][0]["lane_id"] = 555.into()),
            "traffic_lights[0].lane_id",
        );
        expect_err(
            &edited(|v| v["route"] = serde_json::json!([[0.0, 0.0]])),
            "route",
        );
        // The later of two equal ids is the one reported.
        expect_err(&edited(|v| v["agents"][0]["id"] = 2.into()), "agents[1].id");
        // The next frame is validated with its own prefix, and may not nest.
        expect_err(
            &edited(|v| v["next_frame"]["format_version"] = 0.into()),
            "next_frame.format_version",
        );
        expect_err(
            &edited(|v| v["next_frame"]["agents"][0]["states"][40]["speed"] = "fast".into()),
            "next_frame.agents[0].states[40].speed",
        );
        let nested = edited(|v| {
            let inner = v["next_frame"].clone();
            v["next_frame"]["next_frame"] = inner;
        });
        expect_err(&nested, "next_frame.next_frame");
    }

    #[test]
    fn coordinates_beyond_the_documented_range_name_the_field() {
        // Issue 17.6: a marking from -1e38 to 1e38 passed (finite in f32) and
        // hung the rasteriser.
        for (edit, field) in [
            ("/map/markings/0/points", "map.markings[0].points[0][0]"),
            ("/map/lanes/1/centerline", "map.lanes[1].centerline[0][0]"),
            ("/map/areas/0/polygon", "map.areas[0].polygon[0][0]"),
            ("/route", "route[0][0]"),
            (
                "/traffic_lights/0/stop_polygon",
                "traffic_lights[0].stop_polygon[0][0]",
            ),
            (
                "/next_frame/map/markings/1/points",
                "next_frame.map.markings[1].points[0][0]",
            ),
        ] {
            let text = edited(|v| {
                let pts = v.pointer_mut(edit).unwrap().as_array_mut().unwrap();
                pts[0] = serde_json::json!([-1e38, 0.5]);
                pts[1] = serde_json::json!([1e38, 0.5]);
            });
            let e = expect_err(&text, field);
            assert!(e.message.contains("100000"), "{e}");
        }
        expect_err(
            &edited(|v| v["agents"][2]["states"][7]["y"] = serde_json::json!(-2e5)),
            "agents[2].states[7].y",
        );
        expect_err(
            &edited(|v| v["expert"]["poses"][3]["x"] = serde_json::json!(1e38)),
            "expert.poses[3].x",
        );
        expect_err(
            &edited(|v| v["map"]["lanes"][0]["width"] = serde_json::json!(1e38)),
            "map.lanes[0].width",
        );
        expect_err(
            &edited(|v| v["ego"]["length"] = serde_json::json!(2e3)),
            "ego.length",
        );
        // The bound itself is allowed.
        let text =
            edited(|v| v["map"]["markings"][0]["points"][0] = serde_json::json!([1e5, -1e5]));
        parse_scene(&text).unwrap();
    }

    #[test]
    fn documented_example_is_valid() {
        let doc = include_str!("../../docs/SCENE_FORMAT.md");
        let start = doc
            .find("## Example")
            .and_then(|i| doc[i..].find("```json\n").map(|j| i + j + 8))
            .unwrap();
        let len = doc[start..].find("```").unwrap();
        let scene = parse_scene(&doc[start..start + len]).unwrap();
        assert_eq!(scene.map.lanes.len(), 2);
        assert_eq!(scene.traffic_lights[0].red.len(), SIM_STATES);
        assert!(scene.agents.is_empty());
        // The example gives its signal, and it is what its light implies.
        let green = diffrefiner::Signal {
            state: diffrefiner::SignalState::Green,
            stop_distance_m: 29.0,
        };
        assert_eq!(scene.ego.signal, green);
        assert_eq!(world::derive_signal(&scene), green);
    }

    #[test]
    fn an_absent_signal_is_derived_a_given_one_kept() {
        use diffrefiner::{Signal, SignalState};
        let scene = rich_scene();
        let derived = world::derive_signal(&scene);
        // The rich scene's light (stop polygon 30..31 m, red at t = 0) on its
        // straight route.
        assert_eq!(derived.state, SignalState::Red);
        assert!((derived.stop_distance_m - 30.0).abs() < 0.5, "{derived:?}");
        let no_signal = |v: &mut serde_json::Value| {
            drop(v["ego"].as_object_mut().unwrap().remove("signal"));
        };
        // Absent in both frames: derived in both.
        let s = parse_scene(&edited(|v| {
            no_signal(v);
            no_signal(&mut v["next_frame"]);
        }))
        .unwrap();
        assert_eq!(s.ego.signal, derived);
        assert_eq!(s.next_frame.unwrap().ego.signal, derived);
        // Absent in one frame only: only that one is derived.
        let s = parse_scene(&edited(|v| no_signal(&mut v["next_frame"]))).unwrap();
        assert_eq!(s.ego.signal, Signal::default(), "given (unknown) is kept");
        assert_eq!(s.next_frame.unwrap().ego.signal, derived);
        // Given, even when it contradicts the lights (the pipeline's view).
        let s = parse_scene(&edited(|v| {
            v["ego"]["signal"] = serde_json::json!({"state": "amber", "stop_distance_m": 12.5})
        }))
        .unwrap();
        assert_eq!(
            s.ego.signal,
            Signal {
                state: SignalState::Amber,
                stop_distance_m: 12.5
            }
        );
        // The exporter always writes it: the derived value survives a round trip.
        let s = parse_scene(&edited(no_signal)).unwrap();
        assert!(scene_to_json(&s).contains("\"signal\""));
        assert_eq!(parse_scene(&scene_to_json(&s)).unwrap(), s);
    }

    #[test]
    fn signal_errors_name_the_field() {
        let with = |sig: serde_json::Value| edited(|v| v["ego"]["signal"] = sig);
        for d in [-10.5, 1000.5, 1e30] {
            let e = expect_err(
                &with(serde_json::json!({"state": "red", "stop_distance_m": d})),
                "ego.signal.stop_distance_m",
            );
            assert!(e.message.contains("1000"), "{e}");
        }
        // 1e39 overflows f32: infinite, refused for a known state.
        expect_err(
            &with(serde_json::json!({"state": "green", "stop_distance_m": 1e39})),
            "ego.signal.stop_distance_m",
        );
        expect_err(
            &edited(|v| {
                v["next_frame"]["ego"]["signal"] =
                    serde_json::json!({"state": "amber", "stop_distance_m": -20.0})
            }),
            "next_frame.ego.signal.stop_distance_m",
        );
        // An unknown signal's distance is ignored.
        parse_scene(&with(
            serde_json::json!({"state": "unknown", "stop_distance_m": 5e3}),
        ))
        .unwrap();
        parse_scene(&with(
            serde_json::json!({"state": "red", "stop_distance_m": -10.0}),
        ))
        .unwrap();
        // Malformed: unknown state, missing or extra fields.
        expect_err(
            &with(serde_json::json!({"state": "blue", "stop_distance_m": 1.0})),
            "ego.signal.state",
        );
        expect_err(&with(serde_json::json!({"state": "red"})), "ego.signal");
        expect_err(
            &with(serde_json::json!({"state": "red", "stop_distance_m": 1.0, "phase": 2})),
            "ego.signal",
        );
    }

    #[test]
    fn garbage_never_panics() {
        let good = scene_to_json(&rich_scene());
        // Every prefix length class and some byte flips: errors, no panics.
        for cut in (0..good.len()).step_by(97) {
            assert!(parse_scene(&good[..cut]).is_err());
        }
        for (i, _) in good.char_indices().step_by(53) {
            let mut s = good.clone();
            s.replace_range(i..i + 1, "#");
            let _ = parse_scene(&s);
        }
    }
}
