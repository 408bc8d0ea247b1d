//! Top-down PNG of a task and one episode: table, boundary, wall/vase/block, goal (with its
//! success radius) and net, turf bumps, and the trajectories of hand (blue) and object (black),
//! with a red cross where a failure happened — so a person can see what the task is and what
//! went wrong.
//!
//! Colours: table beige; boundary red outline; wall dark grey; vase blue disc; the block's
//! placements orange squares (last one solid); goal green disc; hand path blue; object path black
//! (start: hollow circle, end: filled); failures red crosses.

use std::path::Path;

use farl_core::{Env, Policy, Result};
use plotters::prelude::*;
use rapier3d::prelude::Vector;

use crate::env::{FailureBench, TaskConfig};
use crate::error::EnvError;
use crate::rollout::{EpisodeOutcome, ACTION_STREAM};
use crate::scene::{ObstacleShape, SceneSpec, NET_BACK, NET_FRONT, NET_HALF_WIDTH};
use crate::scripted::add_noise;
use crate::tasks::{Layout, Task};
use farl_core::rng::{derive_seed, rng_from_seed};
use farl_core::ActMode;

/// What was drawn.
#[derive(Clone, Debug)]
pub struct EpisodeTrace {
    /// The layout of the episode.
    pub layout: Layout,
    /// Hand positions, one per step (the first is the reset state).
    pub hand: Vec<Vector>,
    /// Object positions.
    pub object: Vec<Vector>,
    /// Obstacle positions (moving block), one per step where there is an obstacle.
    pub obstacle: Vec<Vector>,
    /// Object positions at failing steps.
    pub failures: Vec<Vector>,
    /// How the episode went.
    pub outcome: EpisodeOutcome,
}

/// Runs one episode of `policy` (plus noise) from `seed` — the same episode
/// [`crate::rollout::run_episode`] runs — and records what [`draw`] needs.
pub fn trace_episode(
    task: Task,
    policy: &dyn Policy,
    noise: f32,
    seed: u64,
) -> Result<EpisodeTrace> {
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut next = obs.clone();
    let mut act = vec![0.0; env.spec().act_dim];
    env.reset(seed, &mut obs)?;
    let layout = env.layout().clone();
    let mut hand = vec![env.hand_position()];
    let mut object = vec![env.object_position()];
    let mut obstacle: Vec<Vector> = env.scene().obstacle_position().into_iter().collect();
    let mut failures = Vec::new();
    let mut outcome = EpisodeOutcome::default();
    let mut rng = rng_from_seed(derive_seed(seed, ACTION_STREAM));
    let mode = if noise > 0.0 {
        ActMode::Sample
    } else {
        ActMode::Mean
    };
    loop {
        policy.act(&obs, mode, &mut rng, &mut act)?;
        add_noise(&mut act, noise, &mut rng);
        let r = env.step(&act, &mut next)?;
        std::mem::swap(&mut obs, &mut next);
        hand.push(env.hand_position());
        object.push(env.object_position());
        obstacle.extend(env.scene().obstacle_position());
        if r.is_failure() {
            failures.push(env.object_position());
        }
        outcome.ret += r.reward;
        outcome.length += 1;
        outcome.success = r.success;
        outcome.failure |= r.is_failure();
        if r.done() {
            break;
        }
    }
    Ok(EpisodeTrace {
        layout,
        hand,
        object,
        obstacle,
        failures,
        outcome,
    })
}

const W: u32 = 640;
const H: u32 = 700;
const X_RANGE: (f32, f32) = (-0.32, 0.32);
const Y_RANGE: (f32, f32) = (0.33, 1.03);

fn px(p: (f32, f32)) -> (i32, i32) {
    let sx = (W as f32) / (X_RANGE.1 - X_RANGE.0);
    let sy = (H as f32) / (Y_RANGE.1 - Y_RANGE.0);
    (
        ((p.0 - X_RANGE.0) * sx) as i32,
        ((Y_RANGE.1 - p.1) * sy) as i32,
    )
}

fn metres(r: f32) -> i32 {
    ((r * W as f32 / (X_RANGE.1 - X_RANGE.0)).round() as i32).max(1)
}

type DrawResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn draw_rect<DB: DrawingBackend>(
    area: &Area<DB>,
    lo: (f32, f32),
    hi: (f32, f32),
    style: ShapeStyle,
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let a = px((lo.0, hi.1));
    let b = px((hi.0, lo.1));
    area.draw(&Rectangle::new([a, b], style))?;
    Ok(())
}

/// The drawing area of [`draw_into`] and its helpers.
type Area<DB> = DrawingArea<DB, plotters::coord::Shift>;

fn draw_into<DB: DrawingBackend>(task: Task, t: &EpisodeTrace, area: Area<DB>) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let spec = task.scene_spec();
    // Back to front: each layer is drawn over the ones before it.
    draw_table(&area)?;
    draw_bumps(&area, &t.layout)?;
    draw_goal(&area, task, &spec, &t.layout)?;
    draw_obstacle(&area, spec.obstacle, t)?;
    draw_paths(&area, task, t)?;
    draw_failure(&area, t)?;
    draw_outcome(&area, t)?;
    area.present()?;
    Ok(())
}

/// The floor, the table top and a 10 cm grid for scale.
fn draw_table<DB: DrawingBackend>(area: &Area<DB>) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    area.fill(&RGBColor(120, 120, 120))?;
    draw_rect(
        area,
        (-0.7, 0.2),
        (0.7, 1.0),
        RGBColor(235, 222, 196).filled(),
    )?;
    let grid = RGBColor(220, 205, 175);
    for i in -3..=3 {
        let x = i as f32 * 0.1;
        area.draw(&PathElement::new(vec![px((x, 0.2)), px((x, 1.0))], grid))?;
    }
    for i in 2..=10 {
        let y = i as f32 * 0.1;
        area.draw(&PathElement::new(vec![px((-0.7, y)), px((0.7, y))], grid))?;
    }
    Ok(())
}

/// The turf bumps' footprints.
fn draw_bumps<DB: DrawingBackend>(area: &Area<DB>, l: &Layout) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    for b in &l.bumps {
        // Footprint of a sphere of radius 0.05 sticking out b[2] metres.
        let r = (2.0 * 0.05 * b[2] - b[2] * b[2]).max(0.0).sqrt();
        area.draw(&Circle::new(
            px((b[0], b[1])),
            metres(r),
            RGBColor(200, 180, 140).filled(),
        ))?;
    }
    Ok(())
}

/// The boundary, the goal with its success radius, and the goal net.
fn draw_goal<DB: DrawingBackend>(
    area: &Area<DB>,
    task: Task,
    spec: &SceneSpec,
    l: &Layout,
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    if let Some(b) = task.boundary() {
        draw_rect(area, (b.x.0, b.y.0), (b.x.1, b.y.1), RED.stroke_width(3))?;
    }
    let g = l.goal;
    area.draw(&Circle::new(
        px((g.x, g.y)),
        metres(task.success_radius()),
        RGBColor(150, 220, 150).filled(),
    ))?;
    area.draw(&Circle::new(
        px((g.x, g.y)),
        4,
        RGBColor(0, 130, 0).filled(),
    ))?;
    if spec.goal_net {
        let dark = RGBColor(60, 60, 60).stroke_width(3);
        let (x0, x1) = (g.x - NET_HALF_WIDTH, g.x + NET_HALF_WIDTH);
        let (y0, y1) = (g.y - NET_FRONT, g.y + NET_BACK);
        area.draw(&PathElement::new(
            vec![px((x0, y0)), px((x0, y1)), px((x1, y1)), px((x1, y0))],
            dark,
        ))?;
    }
    Ok(())
}

/// The wall, the vase, or every placement of the block (the last one solid).
fn draw_obstacle<DB: DrawingBackend>(
    area: &Area<DB>,
    obstacle: Option<ObstacleShape>,
    t: &EpisodeTrace,
) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let footprint =
        |c: (f32, f32), h: [f32; 3]| ((c.0 - h[0], c.1 - h[1]), (c.0 + h[0], c.1 + h[1]));
    match obstacle {
        Some(ObstacleShape::Wall { center, half }) => {
            let (lo, hi) = footprint((center[0], center[1]), half);
            draw_rect(area, lo, hi, RGBColor(70, 70, 70).filled())?;
        }
        Some(ObstacleShape::Vase { radius, .. }) => {
            if let Some(v) = t.layout.obstacle {
                area.draw(&Circle::new(
                    px((v.x, v.y)),
                    metres(radius),
                    RGBColor(40, 90, 200).filled(),
                ))?;
            }
        }
        Some(ObstacleShape::Block { half }) => {
            let mut last: Option<Vector> = None;
            for p in &t.obstacle {
                if last.is_none_or(|q| (q - *p).length() > 1e-4) {
                    let (lo, hi) = footprint((p.x, p.y), half);
                    draw_rect(area, lo, hi, RGBColor(240, 170, 90).stroke_width(2))?;
                    last = Some(*p);
                }
            }
            if let Some(p) = t.obstacle.last() {
                let (lo, hi) = footprint((p.x, p.y), half);
                draw_rect(area, lo, hi, RGBColor(230, 130, 30).filled())?;
            }
        }
        None => {}
    }
    Ok(())
}

/// The hand's (blue) and the object's (black) paths, the object's start (hollow) and end
/// (filled), and the hand's last position.
fn draw_paths<DB: DrawingBackend>(area: &Area<DB>, task: Task, t: &EpisodeTrace) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let path = |ps: &[Vector]| ps.iter().map(|p| px((p.x, p.y))).collect::<Vec<_>>();
    area.draw(&PathElement::new(
        path(&t.hand),
        RGBColor(30, 80, 230).stroke_width(2),
    ))?;
    area.draw(&PathElement::new(path(&t.object), BLACK.stroke_width(3)))?;
    let r = metres(task.object().radius());
    if let (Some(a), Some(b)) = (t.object.first(), t.object.last()) {
        area.draw(&Circle::new(px((a.x, a.y)), r, BLACK.stroke_width(2)))?;
        area.draw(&Circle::new(
            px((b.x, b.y)),
            r,
            RGBColor(40, 40, 40).filled(),
        ))?;
    }
    if let Some(h) = t.hand.last() {
        area.draw(&Circle::new(
            px((h.x, h.y)),
            5,
            RGBColor(30, 80, 230).filled(),
        ))?;
    }
    Ok(())
}

/// A red cross where the first failure happened.
fn draw_failure<DB: DrawingBackend>(area: &Area<DB>, t: &EpisodeTrace) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    for f in t.failures.iter().take(1) {
        let (cx, cy) = px((f.x, f.y));
        let s = 12;
        let red = RED.stroke_width(4);
        area.draw(&PathElement::new(
            vec![(cx - s, cy - s), (cx + s, cy + s)],
            red,
        ))?;
        area.draw(&PathElement::new(
            vec![(cx - s, cy + s), (cx + s, cy - s)],
            red,
        ))?;
    }
    Ok(())
}

/// The outcome strip along the top: green = success, red = failure, grey = neither.
fn draw_outcome<DB: DrawingBackend>(area: &Area<DB>, t: &EpisodeTrace) -> DrawResult<()>
where
    DB::ErrorType: 'static,
{
    let strip = if t.outcome.failure {
        RED
    } else if t.outcome.success {
        RGBColor(0, 160, 0)
    } else {
        RGBColor(150, 150, 150)
    };
    area.draw(&Rectangle::new([(0, 0), (W as i32, 10)], strip.filled()))?;
    Ok(())
}

/// Draws `trace` to a PNG at `out` (written to a temporary sibling, then renamed).
pub fn draw(task: Task, trace: &EpisodeTrace, out: &Path) -> Result<()> {
    let fail = |detail: String| EnvError::Render {
        path: out.display().to_string(),
        detail,
    };
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| farl_core::Error::io(parent, e))?;
    }
    // The image encoder picks the format from the extension, so the temporary name keeps `.png`.
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = out.with_file_name(format!(".{name}.tmp.png"));
    {
        let backend = BitMapBackend::new(&tmp, (W, H));
        draw_into(task, trace, backend.into_drawing_area()).map_err(|e| fail(e.to_string()))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| farl_core::Error::io(out, e))?;
    Ok(())
}
