//! `drive --gif DIR`: pictures of the routes (docs/CLOSED_LOOP.md,
//! "Pictures").
//!
//! Per route, `DIR/route-<index>.gif`: one frame every [`FRAME_TICKS`]
//! simulation steps (0.5 s: every plan at 2 Hz, every fifth at 10 Hz),
//! encoded as the route is driven, showing a [`VIEW_M`]-metre square of
//! the town, north up, that follows the ego (it jumps when the point
//! [`LEAD_M`] ahead of the ego comes within 30 m of its edge): the roads,
//! the signal aspects at the stop lines, the traffic, pedestrians and
//! parked cars, the route, the planner's candidates and selection, the
//! safety filter's rejections, the infractions so far, and a status bar.
//! Between jumps the map is drawn once and each frame stores only the
//! pixels that changed (transparent elsewhere), about 2–4 KB a frame. And
//! `DIR/route-<index>.png`: the town around the route with the driven path
//! coloured by speed and the infractions marked, above a timeline of speed
//! and infractions, from small per-step records (time, position, speed).
//!
//! Drawing only reads the state of the loop: the driving, and so every JSON
//! output, is the same with and without pictures. The drawing uses the BEV
//! helpers of [`crate::render`]; the GIF has one fixed global palette
//! ([`palette`]), so the files are a function of the route alone.

use super::ego::Bicycle;
use super::metrics::{End, Infraction, RouteResult};
use super::town::{Route, Town};
use super::traffic::Traffic;
use crate::fmath::DetMath;
use crate::geom::{self, P2};
use crate::render;
use crate::world::roads::Aspect;
use crate::world::AgentKind;
use anyhow::Context;
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M};
use diffrefiner::{EgoStatus, SignalState, Trajectory};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use tiny_skia::{Color, Pixmap, Transform};

/// Side of the square view, metres.
pub const VIEW_M: f32 = 100.0;
/// The view follows the point this far ahead of the ego, metres ...
pub const LEAD_M: f32 = 25.0;
/// ... centring on it when it is farther than this from the view's centre
/// (along x or y), metres: on a straight road at least 55 m ahead of the
/// ego are in view.
pub const RECENTRE_M: f32 = 20.0;
/// The widths of the view a GIF may have, pixels.
pub const GIF_PX: std::ops::RangeInclusive<u32> = 32..=2000;
/// Simulation steps (0.1 s) between frames: 0.5 s.
pub const FRAME_TICKS: usize = 5;
/// Frame delay, GIF hundredths of a second: 0.5 s of driving plays in 0.1 s
/// (five times real time).
pub const DELAY_CS: u16 = 10;
/// Glyph cell of the status bar's text, pixels (a glyph is 3 × 5 cells).
const BAR_SCALE: u32 = 2;
/// Height of the status bar under the view, pixels.
pub const BAR_PX: u32 = 5 * BAR_SCALE + 8;
/// Speed at the top of the speed colour scale, m/s.
pub const SPEED_MAX: f32 = 15.0;

/// Grass around the roads.
const GRASS: [u8; 4] = [45, 60, 40, 255];
/// Background of the bars and strips.
const DARK: [u8; 4] = [15, 15, 18, 255];
/// Candidates that are not selected, thin.
pub const CANDIDATE_RGBA: [u8; 4] = [255, 230, 60, 200];
/// Candidates the safety filter rejected: thin, dashed.
pub const REJECTED_RGBA: [u8; 4] = [255, 90, 200, 220];
/// The plan followed: bold.
pub const SELECTED_RGBA: [u8; 4] = [0, 255, 120, 255];
/// The ring around the ego while it follows the braking fallback.
pub const FALLBACK_RGB: [u8; 3] = [255, 153, 0];

/// Marker colour (exact palette colours) and label of each infraction.
pub fn marker(what: Infraction) -> ([u8; 3], &'static str) {
    match what {
        Infraction::CollisionPedestrian => ([255, 0, 0], "PED"),
        Infraction::CollisionVehicle => ([255, 0, 255], "CAR"),
        Infraction::CollisionStatic => ([255, 153, 0], "OBJ"),
        Infraction::CollisionLayout => ([255, 255, 0], "ROAD"),
        Infraction::RedLight => ([0, 255, 255], "RED"),
        Infraction::FailedToYield => ([0, 153, 255], "YIELD"),
        Infraction::JunctionBlocked => ([153, 102, 255], "BLOCK"),
    }
}

/// Colour of a signal aspect at the stop lines (translucent).
fn aspect_rgba(a: Aspect) -> [u8; 4] {
    match a {
        Aspect::Red => [255, 40, 40, 210],
        Aspect::Amber => [255, 190, 0, 210],
        Aspect::Green => [40, 255, 80, 210],
    }
}

/// Colour of a speed: blue (standing) → cyan → yellow → red ([`SPEED_MAX`]).
pub fn speed_rgb(v: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 4] = [
        [40.0, 80.0, 255.0],
        [0.0, 220.0, 220.0],
        [255.0, 230.0, 0.0],
        [255.0, 40.0, 40.0],
    ];
    let x = (v / SPEED_MAX).clamp(0.0, 1.0) * 3.0;
    let i = (x as usize).min(2);
    let f = x - i as f32;
    let c = |k: usize| (STOPS[i][k] + (STOPS[i + 1][k] - STOPS[i][k]) * f).round() as u8;
    [c(0), c(1), c(2)]
}

/// Palette index of "unchanged since the last frame" (transparent).
pub const TRANSPARENT: u8 = 255;

/// The GIF's global palette: the 6 × 6 × 6 colour cube (levels 0, 51, …,
/// 255), [`GREYS`] greys, the exact colours of the map's surfaces
/// ([`exact_colours`]), and [`TRANSPARENT`]; 256 RGB triples.
pub fn palette() -> Vec<u8> {
    let mut p = Vec::with_capacity(768);
    for r in 0..6u8 {
        for g in 0..6u8 {
            for b in 0..6u8 {
                p.extend([r * 51, g * 51, b * 51]);
            }
        }
    }
    for k in 0..GREYS {
        let v = ((k * 255 + (GREYS - 1) / 2) / (GREYS - 1)) as u8;
        p.extend([v, v, v]);
    }
    for c in exact_colours() {
        p.extend(c);
    }
    p.extend([0, 0, 0]);
    debug_assert_eq!(p.len(), 768);
    p
}

/// Greys of the palette.
pub const GREYS: u32 = 256 - 216 - EXACT as u32 - 1;
const EXACT: usize = 8;

/// Colours the palette holds exactly: grass, the bars' background and the
/// six area classes (the large flat regions of every frame).
pub fn exact_colours() -> [[u8; 3]; EXACT] {
    use crate::world::AreaClass as A;
    let rgb = |c: [u8; 4]| [c[0], c[1], c[2]];
    [
        rgb(GRASS),
        rgb(DARK),
        rgb(render::area_rgba(A::Road)),
        rgb(render::area_rgba(A::Intersection)),
        rgb(render::area_rgba(A::Parking)),
        rgb(render::area_rgba(A::Walkway)),
        rgb(render::area_rgba(A::Crosswalk)),
        rgb(render::area_rgba(A::Restricted)),
    ]
}

/// Palette index of (r, g, b): an exact colour's own, else the nearest
/// cube colour or grey, whichever is closer (the cube on a tie); never
/// [`TRANSPARENT`].
pub fn palette_index(exact: &[[u8; 3]; EXACT], r: u8, g: u8, b: u8) -> u8 {
    if let Some(k) = exact.iter().position(|c| *c == [r, g, b]) {
        return (216 + GREYS) as u8 + k as u8;
    }
    let n = GREYS as i32 - 1;
    let c = [r as i32, g as i32, b as i32];
    let q = c.map(|x| (x + 25) / 51);
    let cube_err: i32 = (0..3).map(|k| (c[k] - q[k] * 51).pow(2)).sum();
    let mean = (c[0] + c[1] + c[2]) / 3;
    let gi = (mean * n + 127) / 255;
    let gv = (gi * 255 + n / 2) / n;
    let grey_err: i32 = c.iter().map(|x| (x - gv).pow(2)).sum();
    if grey_err < cube_err {
        216 + gi as u8
    } else {
        (q[0] * 36 + q[1] * 6 + q[2]) as u8
    }
}

/// The view centred on `c` (snapped to the pixel grid) in a `px`-pixel
/// frame.
pub fn frame_view(c: P2, px: u32) -> MapView {
    let s = px as f32 / VIEW_M;
    let c = c.map(|x| (x * s).round() / s);
    let h = VIEW_M / 2.0;
    MapView {
        ox: 0.0,
        oy: 0.0,
        px_per_m: s,
        lo: [c[0] - h, c[1] - h],
        hi: [c[0] + h, c[1] + h],
    }
}

/// A plan as the pictures show it.
#[derive(Debug, Clone)]
pub struct Shot {
    /// The candidates in the ego frame: the model's 20, or the one plan of
    /// the other planners.
    pub candidates: Vec<Trajectory>,
    /// The one followed.
    pub selected: usize,
    /// Safety filter: bit i set = candidate i rejected.
    pub rejected: u32,
    /// The output was the braking fallback (`DR_FLAG_FALLBACK`).
    pub fallback: bool,
    /// The safety filter rejected every candidate: the fallback brakes.
    pub safety_brake: bool,
    /// The safety filter changed the network's selection.
    pub reselected: bool,
}

impl Shot {
    /// The single plan of expert, cv and cv-stop.
    pub fn single(plan: Trajectory) -> Self {
        Shot {
            candidates: vec![plan],
            selected: 0,
            rejected: 0,
            fallback: false,
            safety_brake: false,
            reselected: false,
        }
    }
}

impl From<&super::planner::FfiPlan> for Shot {
    /// The model's output (on the fallback its 20 candidates are one braking
    /// trajectory: drawn once).
    fn from(out: &super::planner::FfiPlan) -> Self {
        use diffrefiner_capi as ffi;
        Shot {
            candidates: if out.fallback {
                vec![out.plan]
            } else {
                out.candidates.to_vec()
            },
            selected: if out.fallback { 0 } else { out.selected },
            rejected: out.safety_rejected,
            fallback: out.fallback,
            safety_brake: out.flags & ffi::DR_FLAG_SAFETY_BRAKE != 0,
            reselected: out.flags & ffi::DR_FLAG_SAFETY_RESELECTED != 0,
        }
    }
}

/// The loop's state at a frame.
pub struct Now<'a> {
    pub town: &'a Town,
    pub traffic: &'a Traffic,
    pub ego: &'a Bicycle,
    pub route: &'a Route,
    /// Route arc length of the ego's centre.
    pub s: f32,
    /// Sim time, seconds.
    pub t: f32,
    pub status: &'a EgoStatus,
}

/// An infraction where and when it happened (the ego's centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    pub t: f32,
    pub at: P2,
    pub what: Infraction,
}

/// What a finished film wrote.
#[derive(Debug, Clone)]
pub struct Report {
    pub gif: PathBuf,
    pub png: PathBuf,
    pub frames: u32,
    pub events: Vec<Event>,
    /// Time and view of each frame.
    pub views: Vec<(f32, MapView)>,
    /// World point → pixel of the summary's map.
    pub map: MapView,
}

/// Where the summary's map is: world metres (x east, right; y north, up)
/// to pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapView {
    pub ox: f32,
    pub oy: f32,
    pub px_per_m: f32,
    pub lo: P2,
    pub hi: P2,
}

impl MapView {
    pub fn transform(&self) -> Transform {
        let s = self.px_per_m;
        Transform::from_row(
            s,
            0.0,
            0.0,
            -s,
            self.ox - self.lo[0] * s,
            self.oy + self.hi[1] * s,
        )
    }

    pub fn pixel(&self, p: P2) -> [f32; 2] {
        [
            self.ox + (p[0] - self.lo[0]) * self.px_per_m,
            self.oy + (self.hi[1] - p[1]) * self.px_per_m,
        ]
    }

    /// Whether world point `p` is inside the view.
    pub fn contains(&self, p: P2) -> bool {
        (self.lo[0]..=self.hi[0]).contains(&p[0]) && (self.lo[1]..=self.hi[1]).contains(&p[1])
    }

    fn size_px(&self) -> (u32, u32) {
        let s = self.px_per_m;
        (
            ((self.hi[0] - self.lo[0]) * s).ceil() as u32,
            ((self.hi[1] - self.lo[1]) * s).ceil() as u32,
        )
    }
}

/// One route's pictures in the making.
pub struct Film {
    index: u64,
    label: String,
    px: u32,
    gif_path: PathBuf,
    png_path: PathBuf,
    encoder: Option<gif::Encoder<BufWriter<File>>>,
    /// The frame being drawn.
    pm: Pixmap,
    /// The map of the current view (drawn once per view).
    background: Pixmap,
    /// Clips to the view (not the status bar).
    mask: Option<tiny_skia::Mask>,
    view: Option<MapView>,
    /// The view moved since the last frame: the next one is whole.
    moved: bool,
    /// Palette indices of the last frame, of this one, and the changed
    /// region.
    prev: Vec<u8>,
    cur: Vec<u8>,
    delta: Vec<u8>,
    frames: u32,
    /// Per simulation step: time, ego centre, speed.
    trail: Vec<(f32, P2, f32)>,
    events: Vec<Event>,
    views: Vec<(f32, MapView)>,
    map: Option<MapView>,
    error: Option<anyhow::Error>,
}

/// Width of the summary picture, pixels.
pub const SUMMARY_W: u32 = 900;
/// Height of its timeline, pixels.
const TIMELINE_H: u32 = 120;
const MARGIN: u32 = 8;
/// Most height of its map, pixels.
const MAP_MAX_H: u32 = 640;
/// Town shown around the route in its map, metres.
const MAP_MARGIN_M: f32 = 40.0;
const TITLE_H: u32 = 5 * 2 + 10;

impl Film {
    /// Starts `dir/route-<index>.gif` with frames `px` pixels wide (the view
    /// plus the status bar below); `label` heads the summary (the planner).
    pub fn new(dir: &Path, index: u64, px: u32, label: &str) -> anyhow::Result<Film> {
        anyhow::ensure!(
            GIF_PX.contains(&px),
            "--gif-px must be in {GIF_PX:?}, got {px}"
        );
        let gif_path = dir.join(format!("route-{index}.gif"));
        let png_path = dir.join(format!("route-{index}.png"));
        let h = px + BAR_PX;
        let file =
            File::create(&gif_path).with_context(|| format!("creating {}", gif_path.display()))?;
        let mut encoder = gif::Encoder::new(BufWriter::new(file), px as u16, h as u16, &palette())
            .with_context(|| format!("writing {}", gif_path.display()))?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .with_context(|| format!("writing {}", gif_path.display()))?;
        let pm = Pixmap::new(px, h).ok_or_else(|| anyhow::anyhow!("cannot allocate {px}x{h}"))?;
        let n = (px * h) as usize;
        Ok(Film {
            index,
            label: label.to_uppercase(),
            px,
            gif_path,
            png_path,
            encoder: Some(encoder),
            background: pm.clone(),
            pm,
            mask: None,
            view: None,
            moved: true,
            prev: vec![0; n],
            cur: vec![0; n],
            delta: Vec::with_capacity(n),
            frames: 0,
            trail: vec![],
            events: vec![],
            views: vec![],
            map: None,
            error: None,
        })
    }

    /// Records the ego after a simulation step.
    pub fn step(&mut self, t: f32, ego: &Bicycle) {
        self.trail.push((t, ego.pos(), ego.v));
    }

    /// Records an infraction at time `t` with the ego's centre at `at`.
    pub fn infraction(&mut self, t: f32, at: P2, what: Infraction) {
        self.events.push(Event { t, at, what });
    }

    /// Draws and encodes one frame (the planner has just planned `shot`).
    pub fn frame(&mut self, now: &Now, shot: &Shot) {
        if self.error.is_some() {
            return;
        }
        self.follow(now);
        self.draw_frame(now, shot);
        let exact = exact_colours();
        for (i, p) in self.cur.iter_mut().zip(self.pm.pixels()) {
            // Opaque: premultiplied is the colour itself.
            *i = palette_index(&exact, p.red(), p.green(), p.blue());
        }
        if let Err(e) = self.encode() {
            self.error = Some(e.context(format!("writing {}", self.gif_path.display())));
        }
        std::mem::swap(&mut self.prev, &mut self.cur);
        self.moved = false;
        self.frames += 1;
        if let Some(v) = self.view {
            self.views.push((now.t, v));
        }
    }

    /// Writes `cur`: whole after the view moved, else the bounding box of
    /// the pixels that changed since `prev`, the unchanged ones transparent.
    fn encode(&mut self) -> anyhow::Result<()> {
        let (w, h) = (self.pm.width() as usize, self.pm.height() as usize);
        let (mut x0, mut y0, mut x1, mut y1) = (0, 0, w, h);
        if !self.moved {
            (x0, y0, x1, y1) = (w, h, 0, 0);
            for y in 0..h {
                let row = y * w..(y + 1) * w;
                let (c, p) = (&self.cur[row.clone()], &self.prev[row]);
                if let Some(a) = c.iter().zip(p).position(|(a, b)| a != b) {
                    let b = w - c.iter().zip(p).rev().position(|(a, b)| a != b).unwrap_or(0);
                    (x0, x1, y0, y1) = (x0.min(a), x1.max(b), y0.min(y), y + 1);
                }
            }
            if x1 <= x0 {
                // Nothing changed: one transparent pixel.
                (x0, y0, x1, y1) = (0, 0, 1, 1);
            }
        }
        self.delta.clear();
        for y in y0..y1 {
            for x in x0..x1 {
                let i = y * w + x;
                let c = self.cur[i];
                self.delta.push(if !self.moved && c == self.prev[i] {
                    TRANSPARENT
                } else {
                    c
                });
            }
        }
        let frame = gif::Frame {
            delay: DELAY_CS,
            left: x0 as u16,
            top: y0 as u16,
            width: (x1 - x0) as u16,
            height: (y1 - y0) as u16,
            transparent: (!self.moved).then_some(TRANSPARENT),
            dispose: gif::DisposalMethod::Keep,
            buffer: std::borrow::Cow::Borrowed(&self.delta),
            ..gif::Frame::default()
        };
        if let Some(enc) = self.encoder.as_mut() {
            enc.write_frame(&frame)?;
        }
        Ok(())
    }

    /// Moves the view when the point [`LEAD_M`] ahead of the ego leaves
    /// the middle of the view (and at the first frame), and redraws the map
    /// of the new view: grass, roads, paint, lane centrelines, the route.
    fn follow(&mut self, now: &Now) {
        let p = now.ego.pos();
        let (s, c) = now.ego.h.dsin_cos();
        let lead = [p[0] + LEAD_M * c, p[1] + LEAD_M * s];
        let off = self.view.map(|v| {
            let c = [(v.lo[0] + v.hi[0]) / 2.0, (v.lo[1] + v.hi[1]) / 2.0];
            (lead[0] - c[0]).abs().max((lead[1] - c[1]).abs())
        });
        if off.is_some_and(|d| d <= RECENTRE_M) {
            return;
        }
        let view = frame_view(lead, self.px);
        let bg = &mut self.background;
        bg.fill(Color::from_rgba8(DARK[0], DARK[1], DARK[2], 255));
        let rect = tiny_skia::Rect::from_xywh(0.0, 0.0, self.px as f32, self.px as f32);
        self.mask = rect.and_then(|r| render::panel_background(bg, r, GRASS));
        let mask = self.mask.as_ref();
        let tf = view.transform();
        let wd = &now.town.world;
        let seen = |l: &[P2]| {
            let (lo, hi) = geom::bounds(l);
            lo[0] <= view.hi[0] && hi[0] >= view.lo[0] && lo[1] <= view.hi[1] && hi[1] >= view.lo[1]
        };
        let areas: Vec<_> = wd
            .areas
            .iter()
            .filter(|a| seen(&a.polygon))
            .cloned()
            .collect();
        let markings: Vec<_> = wd
            .markings
            .iter()
            .filter(|m| seen(&m.points))
            .cloned()
            .collect();
        let lanes: Vec<_> = wd
            .lanes
            .iter()
            .filter(|l| seen(&l.centerline))
            .cloned()
            .collect();
        render::draw_areas(bg, &areas, tf, mask);
        render::draw_markings(bg, &markings, tf, mask);
        render::draw_centrelines(bg, &lanes, tf, mask);
        render::draw_route(bg, &now.route.line, tf, mask);
        self.view = Some(view);
        self.moved = true;
    }

    fn draw_frame(&mut self, now: &Now, shot: &Shot) {
        let Some(view) = self.view else {
            return;
        };
        let tf = view.transform();
        let pm = &mut self.pm;
        pm.data_mut().copy_from_slice(self.background.data());
        let mask = self.mask.as_ref();
        let wd = &now.town.world;
        for j in &now.town.junctions {
            if j.signals.is_none() || geom::dist(j.center, now.ego.pos()) > VIEW_M {
                continue;
            }
            for (ai, arm) in j.arms.iter().enumerate() {
                let Some(a) = j.aspect(ai, now.t) else {
                    continue;
                };
                for &l in &arm.incoming {
                    let poly = j.stop_polygon(wd.lane(l));
                    render::fill_polygon(pm, &poly, aspect_rgba(a), tf, mask);
                }
            }
        }
        // The agents and the plans in the ego frame, drawn through the ego's
        // pose.
        let (sn, cs) = now.ego.h.dsin_cos();
        let ego_tf = tf.pre_concat(Transform::from_row(cs, sn, -sn, cs, now.ego.x, now.ego.y));
        let mut scene = super::scene_at(
            now.town,
            now.traffic,
            now.ego,
            now.route,
            now.s,
            now.t,
            now.status,
        );
        // The still objects (parked cars) come after the ego, the cars and
        // the pedestrians in `Traffic::objects`: drawn as static objects.
        let first_still = (now.traffic.cars.len() + now.traffic.peds.len() + 1) as u32;
        for a in &mut scene.agents {
            if a.id >= first_still {
                a.kind = AgentKind::StaticObject;
            }
        }
        render::draw_agents(pm, &scene.agents, ego_tf, mask);
        render::draw_ego(pm, EGO_LENGTH_M, EGO_WIDTH_M, ego_tf, mask);
        for (i, c) in shot.candidates.iter().enumerate() {
            if i == shot.selected {
                continue;
            }
            let rejected = shot.rejected >> i & 1 == 1;
            let rgba = if rejected {
                REJECTED_RGBA
            } else {
                CANDIDATE_RGBA
            };
            render::draw_trajectory(pm, ego_tf, &c.poses, rgba, 0.15, rejected, mask);
        }
        if let Some(c) = shot.candidates.get(shot.selected) {
            render::draw_trajectory(pm, ego_tf, &c.poses, SELECTED_RGBA, 0.45, false, mask);
        }
        if shot.fallback {
            let [r, g, b] = FALLBACK_RGB;
            render::stroke_circle(pm, [0.0, 0.0], 4.0, [r, g, b, 255], 0.6, ego_tf, mask);
        }
        let r = (6.0 / view.px_per_m).max(1.6);
        draw_markers(pm, &self.events, r, &view, tf, mask);
        self.status_bar(now, shot);
    }

    /// The bar under the view: signal aspect square, time, speed, command,
    /// the planner's state and the infraction count, over a speed bar.
    fn status_bar(&mut self, now: &Now, shot: &Shot) {
        let (px, y0) = (self.px, self.px);
        let pm = &mut self.pm;
        let sig = match now.status.signal.state {
            SignalState::Red => Some(Aspect::Red),
            SignalState::Amber => Some(Aspect::Amber),
            SignalState::Green => Some(Aspect::Green),
            _ => None,
        };
        fill_px_rect(pm, 0, y0, px, BAR_PX, DARK);
        let y = y0 + 3;
        let sq = 5 * BAR_SCALE;
        let sq_rgba = sig.map_or([70, 70, 70, 255], |a| {
            let [r, g, b, _] = aspect_rgba(a);
            [r, g, b, 255]
        });
        fill_px_rect(pm, 3, y, sq, sq, sq_rgba);
        let cmd = render::command_name(now.status.command);
        let mut text = format!("T {:.1} V {:.1} {cmd}", now.t, now.ego.v);
        if now.status.signal.state != SignalState::Unknown {
            text.push_str(&format!(" {:.0}", now.status.signal.stop_distance_m));
        }
        let mut x = render::draw_text_scaled(
            pm,
            3 + sq + 2 * BAR_SCALE,
            y,
            &text,
            [230, 230, 230],
            BAR_SCALE,
        );
        let flag = if shot.safety_brake {
            Some("SAFETY BRAKE")
        } else if shot.fallback {
            Some("FALLBACK")
        } else if shot.reselected {
            Some("RESELECTED")
        } else {
            None
        };
        if let Some(f) = flag {
            x = render::draw_text_scaled(pm, x + 4 * BAR_SCALE, y, f, FALLBACK_RGB, BAR_SCALE);
        }
        if !self.events.is_empty() {
            let n = format!("INF {}", self.events.len());
            render::draw_text_scaled(pm, x + 4 * BAR_SCALE, y, &n, [255, 80, 80], BAR_SCALE);
        }
        // Speed bar along the bottom edge.
        let len = ((now.ego.v / SPEED_MAX).clamp(0.0, 1.0) * px as f32) as u32;
        let [r, g, b] = speed_rgb(now.ego.v);
        fill_px_rect(pm, 0, y0 + BAR_PX - 3, len, 3, [r, g, b, 255]);
    }

    /// Ends the route: finishes the GIF and writes the summary PNG.
    pub fn end(&mut self, town: &Town, route: &Route, result: &RouteResult) {
        if let Some(enc) = self.encoder.take() {
            let done = enc.into_inner().map_err(anyhow::Error::from).and_then(|w| {
                w.into_inner()
                    .map_err(|e| anyhow::Error::from(e.into_error()))
            });
            if let Err(e) = done {
                self.error
                    .get_or_insert(e.context(format!("writing {}", self.gif_path.display())));
            }
        }
        if self.error.is_some() {
            return;
        }
        match self.summary(town, route, result) {
            Ok(pm) => {
                if let Err(e) = pm.save_png(&self.png_path) {
                    self.error = Some(anyhow::anyhow!("writing {}: {e}", self.png_path.display()));
                }
            }
            Err(e) => self.error = Some(e),
        }
    }

    /// The outcome: the files written, or the first error.
    pub fn finish(self) -> anyhow::Result<Report> {
        if let Some(e) = self.error {
            return Err(e);
        }
        anyhow::ensure!(self.encoder.is_none(), "route {} not ended", self.index);
        Ok(Report {
            gif: self.gif_path,
            png: self.png_path,
            frames: self.frames,
            events: self.events,
            views: self.views,
            map: self
                .map
                .ok_or_else(|| anyhow::anyhow!("no summary drawn"))?,
        })
    }

    /// The summary picture: title, the town with the route, the driven path
    /// coloured by speed and the infractions, and the timeline.
    fn summary(&mut self, town: &Town, route: &Route, r: &RouteResult) -> anyhow::Result<Pixmap> {
        let wd = &town.world;
        // The route and the driven path with a margin, at most 2 px/m and
        // MAP_MAX_H tall, widened to the picture's width.
        let mut lo = [f32::INFINITY; 2];
        let mut hi = [f32::NEG_INFINITY; 2];
        for p in route.line.iter().chain(self.trail.iter().map(|t| &t.1)) {
            lo = [lo[0].min(p[0]), lo[1].min(p[1])];
            hi = [hi[0].max(p[0]), hi[1].max(p[1])];
        }
        anyhow::ensure!(lo[0] <= hi[0] && lo[1] <= hi[1], "an empty route");
        let (lo, hi) = (lo.map(|x| x - MAP_MARGIN_M), hi.map(|x| x + MAP_MARGIN_M));
        let inner = (SUMMARY_W - 2 * MARGIN) as f32;
        let s = (inner / (hi[0] - lo[0]))
            .min(MAP_MAX_H as f32 / (hi[1] - lo[1]))
            .min(2.0);
        let (cx, half) = ((lo[0] + hi[0]) / 2.0, inner / s / 2.0);
        let map = MapView {
            ox: MARGIN as f32,
            oy: (TITLE_H + MARGIN) as f32,
            px_per_m: s,
            lo: [cx - half, lo[1]],
            hi: [cx + half, hi[1]],
        };
        let (mw, mh) = map.size_px();
        let tl_y = TITLE_H + MARGIN + mh + MARGIN;
        let height = tl_y + TIMELINE_H + TITLE_H;
        let mut pm = Pixmap::new(SUMMARY_W, height)
            .ok_or_else(|| anyhow::anyhow!("cannot allocate {SUMMARY_W}x{height}"))?;
        pm.fill(Color::from_rgba8(DARK[0], DARK[1], DARK[2], 255));
        // Map.
        let rect = tiny_skia::Rect::from_xywh(map.ox, map.oy, mw as f32, mh as f32);
        let mask = rect.and_then(|r| render::panel_background(&mut pm, r, GRASS));
        let mask = mask.as_ref();
        let tf = map.transform();
        render::draw_areas(&mut pm, &wd.areas, tf, mask);
        render::draw_markings(&mut pm, &wd.markings, tf, mask);
        render::stroke_polyline(
            &mut pm,
            route.line.iter().copied(),
            [0, 255, 120, 90],
            7.0 / s,
            None,
            tf,
            mask,
        );
        // The driven path, every 0.5 s, coloured by speed.
        let pts: Vec<&(f32, P2, f32)> = self.trail.iter().step_by(FRAME_TICKS).collect();
        for w2 in pts.windows(2) {
            let [r8, g, b] = speed_rgb(w2[1].2);
            render::stroke_polyline(
                &mut pm,
                [w2[0].1, w2[1].1],
                [r8, g, b, 255],
                3.0 / s,
                None,
                tf,
                mask,
            );
        }
        if let Some(&(_, p, _)) = self.trail.first() {
            render::fill_circle(&mut pm, p, 5.0 / s, [245, 245, 245, 255], tf, mask);
        }
        if let Some(&(_, p, _)) = self.trail.last() {
            render::fill_circle(&mut pm, p, 5.0 / s, [20, 20, 20, 255], tf, mask);
            render::fill_circle(&mut pm, p, 3.0 / s, [245, 245, 245, 255], tf, mask);
        }
        draw_markers(&mut pm, &self.events, 6.0 / s, &map, tf, mask);
        // Title.
        let end = match r.end {
            End::Completed => "COMPLETED",
            End::RouteDeviation => "ROUTE DEVIATION",
            End::Blocked => "BLOCKED",
            End::Timeout => "TIMEOUT",
        };
        let title = format!(
            "ROUTE {} {}  {} M {} JUNCTIONS  {end}  RC {:.2} DS {:.2}  {:.0} S",
            self.index, self.label, r.length_m as u32, r.junctions, r.rc, r.ds, r.sim_time_s
        );
        render::draw_text_scaled(&mut pm, MARGIN, 5, &title, [230, 230, 230], 2);
        self.timeline(&mut pm, tl_y, r.sim_time_s.max(0.1));
        self.map = Some(map);
        Ok(pm)
    }

    /// Speed over time (grid lines every 5 m/s and 10 s) with a vertical
    /// line at each infraction, and the colour keys below.
    fn timeline(&self, pm: &mut Pixmap, y0: u32, t_end: f32) {
        let x0 = MARGIN as f32;
        let w = (SUMMARY_W - 2 * MARGIN) as f32;
        let h = TIMELINE_H as f32;
        let y0f = y0 as f32;
        fill_px_rect(pm, MARGIN, y0, w as u32, TIMELINE_H, [28, 28, 34, 255]);
        let id = Transform::identity();
        let xy = |t: f32, v: f32| {
            [
                x0 + t / t_end * w,
                y0f + h - (v / SPEED_MAX).clamp(0.0, 1.0) * h,
            ]
        };
        for v in [5.0, 10.0] {
            render::stroke_polyline(
                pm,
                [xy(0.0, v), xy(t_end, v)],
                [70, 70, 80, 255],
                1.0,
                None,
                id,
                None,
            );
        }
        let mut t = 10.0;
        while t < t_end {
            render::stroke_polyline(
                pm,
                [xy(t, 0.0), xy(t, SPEED_MAX)],
                [50, 50, 58, 255],
                1.0,
                None,
                id,
                None,
            );
            t += 10.0;
        }
        let mut label_x: Vec<f32> = vec![];
        for e in &self.events {
            let (rgb, label) = marker(e.what);
            let [r, g, b] = rgb;
            let [x, _] = xy(e.t, 0.0);
            // Labels closer than 30 px to an earlier one go a line down.
            let k = label_x.iter().filter(|&&o| (o - x).abs() < 30.0).count() as u32;
            label_x.push(x);
            render::stroke_polyline(
                pm,
                [xy(e.t, 0.0), xy(e.t, SPEED_MAX)],
                [r, g, b, 255],
                2.0,
                None,
                id,
                None,
            );
            render::draw_text_scaled(pm, x as u32 + 3, y0 + 3 + 7 * (k % 16), label, rgb, 1);
        }
        for w2 in self.trail.windows(2) {
            let [r, g, b] = speed_rgb(w2[1].2);
            render::stroke_polyline(
                pm,
                [xy(w2[0].0, w2[0].2), xy(w2[1].0, w2[1].2)],
                [r, g, b, 255],
                2.0,
                None,
                id,
                None,
            );
        }
        // Keys: the speed scale, then each infraction's colour.
        let ky = y0 + TIMELINE_H + 6;
        let mut x = render::draw_text_scaled(pm, MARGIN, ky, "0", [230, 230, 230], 2) + 4;
        for k in 0..60u32 {
            let [r, g, b] = speed_rgb(k as f32 / 59.0 * SPEED_MAX);
            fill_px_rect(pm, x + k, ky, 1, 10, [r, g, b, 255]);
        }
        x = render::draw_text_scaled(pm, x + 64, ky, "15 M/S", [230, 230, 230], 2) + 16;
        for what in Infraction::ALL {
            let (rgb, label) = marker(what);
            x = render::draw_text_scaled(pm, x, ky, label, rgb, 2) + 12;
        }
    }
}

/// The infraction markers in `view` (mapped by `tf`): a disc of radius `r`
/// metres with a dark rim at each, then the labels right of them (an
/// event's label goes one line down for each earlier event closer than
/// [`LABEL_NEAR_PX`], under the label of the first of those).
fn draw_markers(
    pm: &mut Pixmap,
    events: &[Event],
    r: f32,
    view: &MapView,
    tf: Transform,
    mask: Option<&tiny_skia::Mask>,
) {
    for e in events.iter().filter(|e| view.contains(e.at)) {
        let ([red, g, b], _) = marker(e.what);
        render::fill_circle(pm, e.at, r * 1.35, [0, 0, 0, 255], tf, mask);
        render::fill_circle(pm, e.at, r, [red, g, b, 255], tf, mask);
    }
    for (i, e) in events.iter().enumerate() {
        if !view.contains(e.at) {
            continue;
        }
        let near = |o: &&Event| geom::dist(o.at, e.at) < LABEL_NEAR_PX / view.px_per_m;
        let slot = events[..i].iter().filter(near).count();
        // Labels of a cluster line up under its first one's.
        let anchor = events[..i].iter().find(near).unwrap_or(e);
        let (rgb, label) = marker(e.what);
        let px = view.pixel(anchor.at);
        let x = px[0] + r * 1.35 * view.px_per_m + 2.0;
        let y = px[1] - 5.0 + 12.0 * slot as f32;
        if x >= 0.0 && y >= 0.0 && x < pm.width() as f32 && y < pm.height() as f32 {
            render::draw_text_scaled(pm, x as u32, y as u32, label, rgb, 2);
        }
    }
}

/// Infractions closer than this (pixels) stack their labels.
const LABEL_NEAR_PX: f32 = 48.0;

/// Fills a pixel rectangle (clipped to the image).
fn fill_px_rect(pm: &mut Pixmap, x: u32, y: u32, w: u32, h: u32, rgba: [u8; 4]) {
    render::fill_polygon(
        pm,
        &[
            [x as f32, y as f32],
            [(x + w) as f32, y as f32],
            [(x + w) as f32, (y + h) as f32],
            [x as f32, (y + h) as f32],
        ],
        rgba,
        Transform::identity(),
        None,
    );
}
