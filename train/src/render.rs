//! `diffrefiner-train render`: a scene drawn in BEV as PNG.
//!
//! Panels, left to right: the map (areas, paint, lane centrelines, route,
//! agents with their future trails, ego, expert and any overlay
//! trajectories), the sensor raster in false colour (ground intensity grey,
//! above-ground returns orange), the ground-truth semantic map, and — when
//! given — a predicted semantic map. [`render_scene`] is the entry point for
//! later tooling that overlays anchors, proposals or refined candidates.

use crate::fmath::DetMath;
use crate::labels::{self, agent_obb_t0};
use crate::sensor;
use crate::world::{self, AgentKind, AreaClass, MarkingClass, Scene};
use anyhow::Context;
use diffrefiner::config::{BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, RASTER_H, RASTER_W, SEG_H, SEG_W};
use diffrefiner::Pose;
use tiny_skia::{
    Color, FillRule, Paint, PathBuilder, Pixmap, PremultipliedColorU8, Rect, Stroke, StrokeDash,
    Transform,
};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Split of the generated scene.
    #[arg(long, value_enum, default_value = "test")]
    pub split: crate::world::Split,
    /// Index of the generated scene.
    #[arg(long, default_value_t = 0)]
    pub index: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Render this JSON scene instead of a generated one.
    #[arg(long)]
    pub scene: Option<std::path::PathBuf>,
    /// Output PNG.
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Seed of the sensor noise in the raster panel (and of the raster the
    /// model sees with --weights); default: the scene's own
    /// (`world::gen::scene_sensor_seed`, as `input` and `eval`).
    #[arg(long)]
    pub sensor_seed: Option<u64>,
    /// Float weight blob (`weights/diffrefiner-f32.bin`): run the candle model
    /// on the scene's raster and overlay its 20 anchors, 20 proposals, 20
    /// refined candidates and the selected plan, with the predicted semantic
    /// map as a fourth panel.
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// DDIM steps of the refiner with --weights.
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// A plan printed by `cargo run --example plan -- --json` (the runtime's
    /// output): overlay its candidates and selected plan.
    #[arg(long)]
    pub plan: Option<std::path::PathBuf>,
}

/// Pixels per metre of the map panel (all panels are the same size).
pub const PX_PER_M: f32 = 8.0;
/// Side of one panel in pixels (the BEV is square: 64 m × 64 m).
pub const PANEL_PX: u32 = ((BEV_X_MAX - BEV_X_MIN) * PX_PER_M) as u32;
/// Gap around and between panels, pixels.
pub const MARGIN_PX: u32 = 8;
/// Height of the title strip above the panels and the legend strip below.
pub const STRIP_PX: u32 = 26;
/// Top edge of the panels.
const TOP_PX: u32 = STRIP_PX;
/// Font scale of titles and legends (glyphs are 3 × 5 cells).
const FONT_SCALE: u32 = 3;

/// How an overlay trajectory is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrajStyle {
    /// Clustered anchors: thin, faint.
    Anchor,
    /// Proposal decoder outputs.
    Proposal,
    /// Refined candidates.
    Refined,
    /// The selected plan: thick, bright.
    Selected,
    /// Any other colour (RGBA) and line width (metres).
    Custom { rgba: [u8; 4], width_m: f32 },
}

impl TrajStyle {
    /// RGBA colour and line width in metres.
    pub fn look(self) -> ([u8; 4], f32) {
        match self {
            TrajStyle::Anchor => ([150, 150, 150, 140], 0.12),
            TrajStyle::Proposal => ([80, 200, 255, 200], 0.15),
            TrajStyle::Refined => ([255, 230, 60, 220], 0.18),
            TrajStyle::Selected => ([0, 255, 120, 255], 0.35),
            TrajStyle::Custom { rgba, width_m } => (rgba, width_m),
        }
    }
}

/// One extra trajectory to draw on the map panel (poses after t = 0; the
/// line starts at the ego origin).
#[derive(Debug, Clone, PartialEq)]
pub struct TrajOverlay {
    pub poses: Vec<Pose>,
    pub style: TrajStyle,
}

/// Extra things to draw over a scene.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Overlays {
    /// Drawn in order, after the expert (so later ones are on top).
    pub trajectories: Vec<TrajOverlay>,
    /// A predicted `SEG_H` × `SEG_W` semantic map (class indices), drawn as a
    /// fourth panel beside the ground truth.
    pub predicted_semantic: Option<Vec<u8>>,
}

/// Colour of each semantic class in the label panels.
pub const CLASS_RGB: [[u8; 3]; 7] = [
    [30, 30, 30],    // background
    [90, 90, 100],   // road
    [170, 150, 110], // walkway
    [90, 170, 255],  // centerline
    [200, 120, 40],  // static object
    [60, 110, 240],  // vehicle
    [250, 70, 70],   // pedestrian
];

const AGENT_RGB: [(AgentKind, [u8; 3]); 4] = [
    (AgentKind::Vehicle, [60, 110, 240]),
    (AgentKind::Pedestrian, [250, 70, 70]),
    (AgentKind::Bicycle, [40, 200, 90]),
    (AgentKind::StaticObject, [200, 120, 40]),
];
const EXPERT_RGBA: [u8; 4] = [255, 60, 220, 255];

fn paint(rgba: [u8; 4]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(rgba[0], rgba[1], rgba[2], rgba[3]);
    p.anti_alias = true;
    p
}

fn stroke(width_m: f32) -> Stroke {
    Stroke {
        width: width_m,
        line_cap: tiny_skia::LineCap::Round,
        line_join: tiny_skia::LineJoin::Round,
        ..Stroke::default()
    }
}

/// A BEV panel on an image: its top-left corner and size in pixels and how
/// ego-frame metres map onto it. Rows run along −x (forward is up), columns
/// along −y (left is left), the BEV grid convention; the panel's top-left
/// corner is the point (`x_max`, `y_max`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevPanel {
    pub ox: f32,
    pub oy: f32,
    pub w_px: u32,
    pub h_px: u32,
    pub px_per_m: f32,
    pub x_max: f32,
    pub y_max: f32,
}

impl BevPanel {
    /// A panel of `render`: the 64 m × 64 m BEV grid at [`PX_PER_M`].
    pub fn scene(ox: f32, oy: f32) -> Self {
        BevPanel {
            ox,
            oy,
            w_px: PANEL_PX,
            h_px: PANEL_PX,
            px_per_m: PX_PER_M,
            x_max: BEV_X_MAX,
            y_max: BEV_Y_MAX,
        }
    }

    /// Ego frame (metres) → image pixels.
    pub fn transform(&self) -> Transform {
        let s = self.px_per_m;
        Transform::from_row(
            0.0,
            -s,
            -s,
            0.0,
            self.ox + self.y_max * s,
            self.oy + self.x_max * s,
        )
    }

    /// Image pixel (x, y, fractional) of ego-frame point `p`.
    pub fn pixel(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.ox + (self.y_max - p[1]) * self.px_per_m,
            self.oy + (self.x_max - p[0]) * self.px_per_m,
        ]
    }

    fn rect(&self) -> Option<Rect> {
        Rect::from_xywh(self.ox, self.oy, self.w_px as f32, self.h_px as f32)
    }

    /// Fills the panel with `rgba` and returns a mask clipping to it.
    pub fn background(&self, pm: &mut Pixmap, rgba: [u8; 4]) -> Option<tiny_skia::Mask> {
        panel_background(pm, self.rect()?, rgba)
    }
}

/// Fills the rectangle `r` (pixels) with `rgba` and returns a mask clipping
/// to it.
pub fn panel_background(pm: &mut Pixmap, r: Rect, rgba: [u8; 4]) -> Option<tiny_skia::Mask> {
    pm.fill_rect(r, &paint(rgba), Transform::identity(), None);
    let mut mask = tiny_skia::Mask::new(pm.width(), pm.height())?;
    mask.fill_path(
        &PathBuilder::from_rect(r),
        FillRule::Winding,
        false,
        Transform::identity(),
    );
    Some(mask)
}

/// Fills the polygon `pts` (metres, mapped by `tf`).
pub fn fill_polygon(
    pm: &mut Pixmap,
    pts: &[[f32; 2]],
    rgba: [u8; 4],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    if let Some(p) = polyline_path(pts.iter().copied(), true) {
        pm.fill_path(&p, &paint(rgba), FillRule::Winding, tf, mask);
    }
}

/// Strokes the polyline `pts` (metres, mapped by `tf`) `width_m` wide,
/// dashed in `dash` (metres on, off) when given.
pub fn stroke_polyline(
    pm: &mut Pixmap,
    pts: impl IntoIterator<Item = [f32; 2]>,
    rgba: [u8; 4],
    width_m: f32,
    dash: Option<(f32, f32)>,
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    let mut st = stroke(width_m);
    if let Some((on, off)) = dash {
        st.dash = StrokeDash::new(vec![on, off], 0.0);
    }
    if let Some(p) = polyline_path(pts, false) {
        pm.stroke_path(&p, &paint(rgba), &st, tf, mask);
    }
}

/// Fills a circle of radius `r` metres about `c`.
pub fn fill_circle(
    pm: &mut Pixmap,
    c: [f32; 2],
    r: f32,
    rgba: [u8; 4],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    if let Some(p) = PathBuilder::from_circle(c[0], c[1], r) {
        pm.fill_path(&p, &paint(rgba), FillRule::Winding, tf, mask);
    }
}

/// Strokes a circle of radius `r` metres about `c`, `width_m` wide.
pub fn stroke_circle(
    pm: &mut Pixmap,
    c: [f32; 2],
    r: f32,
    rgba: [u8; 4],
    width_m: f32,
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    if let Some(p) = PathBuilder::from_circle(c[0], c[1], r) {
        pm.stroke_path(&p, &paint(rgba), &stroke(width_m), tf, mask);
    }
}

fn polyline_path(pts: impl IntoIterator<Item = [f32; 2]>, close: bool) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    for (i, p) in pts.into_iter().enumerate() {
        if i == 0 {
            pb.move_to(p[0], p[1]);
        } else {
            pb.line_to(p[0], p[1]);
        }
    }
    if close {
        pb.close();
    }
    pb.finish()
}

/// Draws a trajectory from the ego origin through `poses` (ego frame),
/// `width_m` wide, dots at the poses; dashed when `dashed`.
pub fn draw_trajectory(
    pm: &mut Pixmap,
    tf: Transform,
    poses: &[Pose],
    rgba: [u8; 4],
    width_m: f32,
    dashed: bool,
    mask: Option<&tiny_skia::Mask>,
) {
    let pts = std::iter::once([0.0, 0.0]).chain(poses.iter().map(|p| [p.x, p.y]));
    let dash = dashed.then_some((4.0 * width_m + 0.4, 4.0 * width_m + 0.4));
    stroke_polyline(pm, pts, rgba, width_m, dash, tf, mask);
    if !dashed {
        for p in poses {
            fill_circle(pm, [p.x, p.y], width_m * 1.2 + 0.1, rgba, tf, mask);
        }
    }
}

/// Colour of an area class.
pub fn area_rgba(c: AreaClass) -> [u8; 4] {
    match c {
        AreaClass::Road => [80, 80, 86, 255],
        AreaClass::Intersection => [88, 88, 94, 255],
        AreaClass::Parking => [72, 72, 92, 255],
        AreaClass::Walkway => [150, 135, 105, 255],
        AreaClass::Crosswalk => [105, 105, 112, 255],
        AreaClass::Restricted => [120, 70, 70, 255],
    }
}

/// Road surfaces, walkways on top, crosswalks on top of both.
pub fn draw_areas(
    pm: &mut Pixmap,
    areas: &[world::Area],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    for pass in [0, 1, 2] {
        for a in areas {
            let layer = match a.class {
                AreaClass::Walkway => 1,
                AreaClass::Crosswalk => 2,
                _ => 0,
            };
            if layer == pass {
                if let Some(p) = polyline_path(a.polygon.iter().copied(), true) {
                    pm.fill_path(&p, &paint(area_rgba(a.class)), FillRule::EvenOdd, tf, mask);
                }
            }
        }
    }
}

/// Painted lines (dashed ones dashed as the sensor sees them).
pub fn draw_markings(
    pm: &mut Pixmap,
    markings: &[world::Marking],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    for m in markings {
        let (rgba, w) = match m.class {
            MarkingClass::CenterDivider => ([240, 200, 40, 255], 0.2),
            MarkingClass::LaneDivider | MarkingClass::RoadEdge => ([235, 235, 235, 255], 0.15),
            MarkingClass::StopLine => ([250, 250, 250, 255], 0.4),
            MarkingClass::CrosswalkStripe => ([240, 240, 240, 255], 0.5),
            MarkingClass::Rail => ([170, 180, 190, 255], 0.1),
        };
        let mut st = stroke(w);
        st.line_cap = tiny_skia::LineCap::Butt;
        if m.dashed {
            st.dash = StrokeDash::new(vec![sensor::DASH_M.0, sensor::DASH_M.1], 0.0);
        }
        if let Some(p) = polyline_path(m.points.iter().copied(), false) {
            pm.stroke_path(&p, &paint(rgba), &st, tf, mask);
        }
    }
}

/// Lane centrelines, thin.
pub fn draw_centrelines(
    pm: &mut Pixmap,
    lanes: &[world::Lane],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    for lane in lanes {
        stroke_polyline(
            pm,
            lane.centerline.iter().copied(),
            [90, 170, 255, 150],
            0.08,
            None,
            tf,
            mask,
        );
    }
}

/// The route: a wide translucent green band.
pub fn draw_route(
    pm: &mut Pixmap,
    route: &[[f32; 2]],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    stroke_polyline(
        pm,
        route.iter().copied(),
        [0, 255, 120, 45],
        2.0,
        None,
        tf,
        mask,
    );
}

/// Colour of an agent's box.
pub fn agent_rgb(kind: AgentKind) -> [u8; 3] {
    AGENT_RGB
        .iter()
        .find(|(k, _)| *k == kind)
        .map(|(_, c)| *c)
        .unwrap_or([255; 3])
}

/// Agents at t = 0: boxes in their kind's colour with a heading arrow and,
/// for moving ones, their future trail.
pub fn draw_agents(
    pm: &mut Pixmap,
    agents: &[world::Agent],
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    for agent in agents {
        let Some(obb) = agent_obb_t0(agent) else {
            continue;
        };
        let rgb = agent_rgb(agent.kind);
        // Future trail: the box centre every 0.5 s.
        if agent.states.iter().any(|s| s.speed.abs() > 0.05) {
            let trail = agent.states.iter().step_by(5).map(|s| [s.x, s.y]);
            stroke_polyline(
                pm,
                trail,
                [rgb[0], rgb[1], rgb[2], 130],
                0.15,
                None,
                tf,
                mask,
            );
        }
        if let Some(p) = polyline_path(obb.corners(), true) {
            pm.fill_path(
                &p,
                &paint([rgb[0], rgb[1], rgb[2], 230]),
                FillRule::Winding,
                tf,
                mask,
            );
            pm.stroke_path(&p, &paint([255, 255, 255, 200]), &stroke(0.08), tf, mask);
        }
        draw_heading_arrow(
            pm,
            tf,
            obb.center,
            obb.heading,
            obb.length * 0.5 + 0.6,
            mask,
        );
    }
}

/// The ego's box at the origin, facing +x.
pub fn draw_ego(
    pm: &mut Pixmap,
    length: f32,
    width: f32,
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    let ego = crate::geom::Obb {
        center: [0.0, 0.0],
        heading: 0.0,
        length,
        width,
    };
    fill_polygon(pm, &ego.corners(), [245, 245, 245, 255], tf, mask);
    draw_heading_arrow(pm, tf, [0.0, 0.0], 0.0, length * 0.5 + 0.8, mask);
}

fn draw_map_panel(pm: &mut Pixmap, scene: &Scene, overlays: &Overlays, ox: f32, oy: f32) {
    let panel = BevPanel::scene(ox, oy);
    let tf = panel.transform();
    // Everything is clipped to the panel.
    let mask = panel.background(pm, [45, 60, 40, 255]);
    let mask = mask.as_ref();
    draw_areas(pm, &scene.map.areas, tf, mask);
    draw_markings(pm, &scene.map.markings, tf, mask);
    draw_centrelines(pm, &scene.map.lanes, tf, mask);
    draw_route(pm, &scene.route, tf, mask);
    for tl in &scene.traffic_lights {
        let red = tl.red.first().copied().unwrap_or(false);
        let rgba = if red {
            [255, 40, 40, 200]
        } else {
            [40, 255, 80, 200]
        };
        fill_polygon(pm, &tl.stop_polygon, rgba, tf, mask);
    }
    // The sensor's roadside clutter (unlabelled), so the raster panel's
    // off-road returns have a visible cause.
    let refl = sensor::ground_reflectance(scene);
    for (obb, _) in sensor::roadside_clutter(
        scene,
        &refl,
        sensor::SensorParams::default().clutter_candidates,
    ) {
        fill_polygon(pm, &obb.corners(), [95, 125, 60, 255], tf, mask);
    }
    draw_agents(pm, &scene.agents, tf, mask);
    draw_ego(pm, scene.ego.length, scene.ego.width, tf, mask);
    draw_trajectory(pm, tf, &scene.expert.poses, EXPERT_RGBA, 0.2, false, None);
    for o in &overlays.trajectories {
        let (rgba, w) = o.style.look();
        draw_trajectory(pm, tf, &o.poses, rgba, w, false, None);
    }
}

fn draw_heading_arrow(
    pm: &mut Pixmap,
    tf: Transform,
    c: [f32; 2],
    heading: f32,
    len: f32,
    mask: Option<&tiny_skia::Mask>,
) {
    let (s, co) = heading.dsin_cos();
    let tip = [c[0] + co * len, c[1] + s * len];
    stroke_polyline(pm, [c, tip], [255, 255, 255, 230], 0.12, None, tf, mask);
}

/// Writes an `h` × `w` grid of colours into the pixmap as square blocks.
fn blit_grid(
    pm: &mut Pixmap,
    ox: u32,
    oy: u32,
    h: usize,
    w: usize,
    colour: impl Fn(usize) -> [u8; 3],
) {
    let (cell_h, cell_w) = (PANEL_PX as usize / h, PANEL_PX as usize / w);
    let width = pm.width() as usize;
    let px = pm.pixels_mut();
    for r in 0..h {
        for c in 0..w {
            let [red, g, b] = colour(r * w + c);
            let Some(col) = PremultipliedColorU8::from_rgba(red, g, b, 255) else {
                continue;
            };
            for y in 0..cell_h {
                let row0 = (oy as usize + r * cell_h + y) * width + ox as usize + c * cell_w;
                px[row0..row0 + cell_w].fill(col);
            }
        }
    }
}

/// False colour of one raster cell: ground intensity as grey, above-ground
/// return density blended towards orange.
pub fn raster_rgb(returns: u8, intensity: u8) -> [u8; 3] {
    let a = returns as f32 / 255.0;
    let g = intensity as f32;
    let orange = [255.0, 150.0, 20.0];
    let mix = |o: f32| (g * (1.0 - a) + o * a).round().clamp(0.0, 255.0) as u8;
    [mix(orange[0]), mix(orange[1]), mix(orange[2])]
}

fn semantic_rgb(map: &[u8], i: usize) -> [u8; 3] {
    map.get(i)
        .and_then(|&v| CLASS_RGB.get(v as usize))
        .copied()
        .unwrap_or([255, 0, 255])
}

/// Renders `scene` (with the sensor raster drawn with noise seed `sensor_seed`)
/// and `overlays` into one image.
pub fn render_scene(
    scene: &Scene,
    sensor_seed: u64,
    overlays: &Overlays,
) -> anyhow::Result<Pixmap> {
    let panels = if overlays.predicted_semantic.is_some() {
        4
    } else {
        3
    };
    let w = MARGIN_PX + panels * (PANEL_PX + MARGIN_PX);
    let h = TOP_PX + PANEL_PX + STRIP_PX;
    let mut pm =
        Pixmap::new(w, h).ok_or_else(|| anyhow::anyhow!("cannot allocate a {w}x{h} image"))?;
    pm.fill(Color::from_rgba8(15, 15, 18, 255));
    let x_of = |k: u32| MARGIN_PX + k * (PANEL_PX + MARGIN_PX);

    draw_map_panel(&mut pm, scene, overlays, x_of(0) as f32, TOP_PX as f32);

    let raster = sensor::render_raster(scene, sensor_seed);
    let n = RASTER_H * RASTER_W;
    blit_grid(&mut pm, x_of(1), TOP_PX, RASTER_H, RASTER_W, |i| {
        raster_rgb(raster[i], raster[n + i])
    });

    let gt = labels::semantic_map(scene);
    blit_grid(&mut pm, x_of(2), TOP_PX, SEG_H, SEG_W, |i| {
        semantic_rgb(&gt, i)
    });
    if let Some(pred) = &overlays.predicted_semantic {
        anyhow::ensure!(
            pred.len() == SEG_H * SEG_W,
            "predicted semantic map has {} cells, expected {}",
            pred.len(),
            SEG_H * SEG_W
        );
        blit_grid(&mut pm, x_of(3), TOP_PX, SEG_H, SEG_W, |i| {
            semantic_rgb(pred, i)
        });
        draw_text(&mut pm, x_of(3), 6, "PREDICTED LABELS", [230, 230, 230]);
    }
    draw_text(
        &mut pm,
        x_of(0),
        6,
        scene_title(scene).as_str(),
        [230, 230, 230],
    );
    draw_text(
        &mut pm,
        x_of(1),
        6,
        "SENSOR GROUND AND RETURNS",
        [230, 230, 230],
    );
    draw_text(&mut pm, x_of(2), 6, "LABELS", [230, 230, 230]);
    let legend_y = TOP_PX + PANEL_PX + 6;
    let mut x = x_of(0);
    let mut keys: Vec<(&str, [u8; 3])> =
        vec![("EXPERT", [EXPERT_RGBA[0], EXPERT_RGBA[1], EXPERT_RGBA[2]])];
    for (name, style) in [
        ("ANCHOR", TrajStyle::Anchor),
        ("PROPOSAL", TrajStyle::Proposal),
        ("REFINED", TrajStyle::Refined),
        ("SELECTED", TrajStyle::Selected),
    ] {
        if overlays.trajectories.iter().any(|o| o.style == style) {
            let (c, _) = style.look();
            keys.push((name, [c[0], c[1], c[2]]));
        }
    }
    for (name, rgb) in keys {
        x = draw_text(&mut pm, x, legend_y, name, rgb) + 4 * FONT_SCALE;
    }
    let mut x = x_of(2);
    for (name, rgb) in ["BG", "ROAD", "WALK", "CL", "STATIC", "VEH", "PED"]
        .iter()
        .zip(CLASS_RGB)
    {
        // The background colour is too dark to read on the dark strip.
        let rgb = if rgb == CLASS_RGB[0] {
            [140, 140, 140]
        } else {
            rgb
        };
        x = draw_text(&mut pm, x, legend_y, name, rgb) + 4 * FONT_SCALE;
    }
    Ok(pm)
}

/// Title of the map panel: the scene's command (the name may hold characters
/// the tiny font lacks).
fn scene_title(scene: &Scene) -> String {
    format!("MAP  COMMAND {}", command_name(scene.command))
}

/// A command in capitals (the tiny font's letters).
pub fn command_name(c: diffrefiner::Command) -> &'static str {
    match c {
        diffrefiner::Command::Left => "LEFT",
        diffrefiner::Command::Straight => "STRAIGHT",
        diffrefiner::Command::Right => "RIGHT",
        diffrefiner::Command::Unknown => "UNKNOWN",
    }
}

/// 3 × 5 glyphs (rows top to bottom, 3 bits each, MSB left) of the capital
/// letters, digits and `. - / :`; anything else draws as a space.
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'J' => [1, 1, 1, 5, 2],
        'Q' => [2, 5, 5, 6, 3],
        'Z' => [7, 1, 2, 4, 7],
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '/' => [1, 1, 2, 4, 4],
        ':' => [0, 2, 0, 2, 0],
        _ => [0; 5],
    }
}

/// Draws `text` with the tiny font at (x, y); returns the x after it.
fn draw_text(pm: &mut Pixmap, x: u32, y: u32, text: &str, rgb: [u8; 3]) -> u32 {
    draw_text_scaled(pm, x, y, text, rgb, FONT_SCALE)
}

/// Draws `text` with the tiny font, each glyph cell `scale` pixels square
/// (a glyph is 3 × 5 cells, 4 cells apart), at (x, y) — the top-left
/// corner; returns the x after it. Pixels outside the image are skipped.
pub fn draw_text_scaled(
    pm: &mut Pixmap,
    x: u32,
    y: u32,
    text: &str,
    rgb: [u8; 3],
    scale: u32,
) -> u32 {
    let Some(col) = PremultipliedColorU8::from_rgba(rgb[0], rgb[1], rgb[2], 255) else {
        return x;
    };
    let (w, h) = (pm.width(), pm.height());
    let mut cx = x;
    for ch in text.chars() {
        for (row, bits) in glyph(ch).iter().enumerate() {
            for bit in 0..3u32 {
                if bits & (4 >> bit) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let (px, py) = (cx + bit * scale + dx, y + row as u32 * scale + dy);
                        if px < w && py < h {
                            pm.pixels_mut()[(py * w + px) as usize] = col;
                        }
                    }
                }
            }
        }
        cx += 4 * scale;
    }
    cx
}

/// Pixel (x, y) of ego-frame point `p` in panel `k` of an image from [`render_scene`].
pub fn panel_pixel(k: u32, p: [f32; 2]) -> (u32, u32) {
    let ox = (MARGIN_PX + k * (PANEL_PX + MARGIN_PX)) as f32;
    let [x, y] = BevPanel::scene(ox, TOP_PX as f32).pixel(p);
    (x.floor() as u32, y.floor() as u32)
}

pub fn run(args: &RenderArgs) -> anyhow::Result<()> {
    let scene = match &args.scene {
        Some(path) => crate::scene_json::read_scene(path)?,
        None => world::generate(args.split, args.seed, args.index),
    };
    let sensor_seed = args
        .sensor_seed
        .unwrap_or_else(|| world::gen::scene_sensor_seed(&scene));
    let mut overlays = Overlays::default();
    if let Some(w) = &args.weights {
        let model = crate::export::LoadedModel::from_blob_file(w)?;
        overlays = model_overlays(&model, &scene, sensor_seed, args.steps)?;
    }
    if let Some(p) = &args.plan {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        overlays
            .trajectories
            .extend(plan_overlays(&text).with_context(|| format!("plan {}", p.display()))?);
    }
    let pm = render_scene(&scene, sensor_seed, &overlays)?;
    pm.save_png(&args.out)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.out.display()))?;
    println!(
        "wrote {} ({}, {}x{})",
        args.out.display(),
        scene.name,
        pm.width(),
        pm.height()
    );
    Ok(())
}

/// The paper's qualitative figure for one scene: the model's anchors,
/// proposals, refined candidates (after `steps` DDIM steps) and selected plan,
/// and its predicted semantic map, on the raster rendered with `sensor_seed`.
pub fn model_overlays(
    model: &crate::export::LoadedModel,
    scene: &Scene,
    sensor_seed: u64,
    steps: usize,
) -> anyhow::Result<Overlays> {
    use crate::export::candidate;
    use diffrefiner::config::NUM_ANCHORS;
    let raster = sensor::render_raster(scene, sensor_seed);
    let ego = crate::export::ego_features(scene);
    let out = model.infer(&raster, &[ego], &[steps])?;
    let o = out
        .first()
        .ok_or_else(|| anyhow::anyhow!("model returned no outputs"))?;
    let st = o
        .step(steps)
        .ok_or_else(|| anyhow::anyhow!("no outputs for {steps} DDIM steps"))?;
    let mut trajectories = Vec::with_capacity(3 * NUM_ANCHORS + 1);
    let sets = [
        (TrajStyle::Anchor, None),
        (TrajStyle::Proposal, Some(&o.proposals)),
        (TrajStyle::Refined, Some(&st.refined)),
    ];
    for (style, values) in sets {
        for k in 0..NUM_ANCHORS {
            let t = match values {
                Some(v) => candidate(v, k),
                None => crate::eval::anchor_plan(&model.anchors, k),
            };
            trajectories.push(TrajOverlay {
                poses: t.poses.to_vec(),
                style,
            });
        }
    }
    trajectories.push(TrajOverlay {
        poses: candidate(&st.refined, st.selected).poses.to_vec(),
        style: TrajStyle::Selected,
    });
    Ok(Overlays {
        trajectories,
        predicted_semantic: Some(o.seg_argmax.clone()),
    })
}

/// Refined candidates and the selected plan from the runtime's JSON plan
/// (`candidates`: `[20][8][3]` x, y, heading; `selected`: index; read by
/// [`crate::scorer::plan_file::PlanFile`]).
pub fn plan_overlays(json: &str) -> anyhow::Result<Vec<TrajOverlay>> {
    let p = crate::scorer::plan_file::PlanFile::parse(json)?;
    let mut v: Vec<TrajOverlay> = p
        .candidates
        .iter()
        .map(|c| TrajOverlay {
            poses: c.clone(),
            style: TrajStyle::Refined,
        })
        .collect();
    v.push(TrajOverlay {
        poses: p.candidates[p.selected].clone(),
        style: TrajStyle::Selected,
    });
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;

    fn rgb_at(pm: &Pixmap, (x, y): (u32, u32)) -> [u8; 3] {
        let c = pm.pixel(x, y).unwrap().demultiply();
        [c.red(), c.green(), c.blue()]
    }

    fn close(a: [u8; 3], b: [u8; 3]) -> bool {
        a.iter()
            .zip(&b)
            .all(|(x, y)| (*x as i32 - *y as i32).abs() <= 12)
    }

    #[test]
    fn overlay_trajectory_is_drawn() {
        let scene = fixtures::occlusion_scene();
        // A plan swerving to y = -10 (off-road, where nothing else is drawn).
        let poses: Vec<Pose> = (1..=8)
            .map(|k| Pose {
                x: 5.0 * k as f32,
                y: -10.0,
                heading: 0.0,
            })
            .collect();
        let overlays = Overlays {
            trajectories: vec![TrajOverlay {
                poses,
                style: TrajStyle::Selected,
            }],
            predicted_semantic: None,
        };
        let plain = render_scene(&scene, 0, &Overlays::default()).unwrap();
        let with = render_scene(&scene, 0, &overlays).unwrap();
        let (want, _) = TrajStyle::Selected.look();
        let want = [want[0], want[1], want[2]];
        for x in [12.5f32, 22.5, 32.5] {
            let px = panel_pixel(0, [x, -10.0]);
            assert!(
                close(rgb_at(&with, px), want),
                "overlay missing at x={x}: {:?}",
                rgb_at(&with, px)
            );
            assert!(!close(rgb_at(&plain, px), want));
        }
        // Away from the line the overlay changes nothing.
        let px = panel_pixel(0, [30.0, -20.0]);
        assert_eq!(rgb_at(&with, px), rgb_at(&plain, px));
    }

    #[test]
    fn panels_show_agents_labels_and_prediction() {
        let scene = fixtures::occlusion_scene();
        let pred = vec![diffrefiner::SemanticClass::Pedestrian as u8; SEG_H * SEG_W];
        let pm = render_scene(
            &scene,
            0,
            &Overlays {
                trajectories: vec![],
                predicted_semantic: Some(pred),
            },
        )
        .unwrap();
        assert_eq!(pm.width(), MARGIN_PX + 4 * (PANEL_PX + MARGIN_PX));
        // Car 1 at (15, 0) is blue-ish in the map panel and class-5 coloured in the label panel.
        let map_px = rgb_at(&pm, panel_pixel(0, [14.0, 0.5]));
        assert!(map_px[2] > map_px[0] + 80, "{map_px:?}");
        assert_eq!(rgb_at(&pm, panel_pixel(2, [14.5, 0.5])), CLASS_RGB[5]);
        assert_eq!(rgb_at(&pm, panel_pixel(2, [40.0, -10.0])), CLASS_RGB[0]);
        assert_eq!(rgb_at(&pm, panel_pixel(3, [40.0, -10.0])), CLASS_RGB[6]);
        // Set DIFFREFINER_RENDER_OUT=file.png to look at an overlay picture.
        if let Ok(out) = std::env::var("DIFFREFINER_RENDER_OUT") {
            let fan = |style, dy: f32| TrajOverlay {
                poses: (1..=8)
                    .map(|k| Pose {
                        x: 4.0 * k as f32,
                        y: dy * (k * k) as f32 / 16.0,
                        heading: 0.0,
                    })
                    .collect(),
                style,
            };
            let trajectories = vec![
                fan(TrajStyle::Anchor, 3.0),
                fan(TrajStyle::Proposal, 2.0),
                fan(TrajStyle::Refined, 1.0),
                fan(TrajStyle::Selected, 0.5),
            ];
            let pred = labels::semantic_map(&fixtures::straight_road(2, 3.5, 8.0));
            let pm = render_scene(
                &scene,
                0,
                &Overlays {
                    trajectories,
                    predicted_semantic: Some(pred),
                },
            )
            .unwrap();
            pm.save_png(out).unwrap();
        }
        // A wrongly sized prediction is an error, not a panic.
        let bad = Overlays {
            trajectories: vec![],
            predicted_semantic: Some(vec![0; 5]),
        };
        assert!(render_scene(&scene, 0, &bad).is_err());
    }

    #[test]
    fn raster_false_colour() {
        assert_eq!(raster_rgb(0, 100), [100, 100, 100]);
        assert_eq!(raster_rgb(255, 100), [255, 150, 20]);
    }

    #[test]
    fn model_overlays_show_every_stage_and_the_predicted_map() {
        let model = crate::export::LoadedModel::random(3).unwrap();
        let scene = fixtures::occlusion_scene();
        let o = model_overlays(&model, &scene, 0, 1).unwrap();
        let count = |st: TrajStyle| o.trajectories.iter().filter(|t| t.style == st).count();
        assert_eq!(count(TrajStyle::Anchor), 20);
        assert_eq!(count(TrajStyle::Proposal), 20);
        assert_eq!(count(TrajStyle::Refined), 20);
        assert_eq!(count(TrajStyle::Selected), 1);
        // The anchors drawn are the model's anchors (end point of anchor 7).
        let a7 = &o.trajectories[7].poses[7];
        assert_eq!(
            [a7.x, a7.y],
            [model.anchors[7 * 16 + 14], model.anchors[7 * 16 + 15]]
        );
        let seg = o.predicted_semantic.as_ref().unwrap();
        assert_eq!(seg.len(), SEG_H * SEG_W);
        assert!(seg.iter().all(|&c| (c as usize) < CLASS_RGB.len()));
        let pm = render_scene(&scene, 0, &o).unwrap();
        let three = render_scene(&scene, 0, &Overlays::default()).unwrap();
        assert!(pm.width() > three.width(), "predicted map panel missing");
    }

    #[test]
    fn plan_json_overlays_candidates_and_the_selected_one() {
        let cand = |y: f32| -> Vec<[f32; 3]> { (1..=8).map(|k| [k as f32, y, 0.0]).collect() };
        let cands: Vec<Vec<[f32; 3]>> = (0..20).map(|k| cand(k as f32)).collect();
        let json = serde_json::json!({"candidates": cands, "selected": 4, "other": 1}).to_string();
        let v = plan_overlays(&json).unwrap();
        assert_eq!(v.len(), 21);
        assert_eq!(v[20].style, TrajStyle::Selected);
        assert_eq!(v[20].poses[3].y, 4.0);
        let bad = serde_json::json!({"candidates": cands, "selected": 20}).to_string();
        assert!(plan_overlays(&bad)
            .unwrap_err()
            .to_string()
            .contains("selected 20"));
        assert!(plan_overlays("{}").is_err());
    }
}
