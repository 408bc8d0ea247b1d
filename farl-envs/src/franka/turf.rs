//! `franka-bounded-soccer`: the soccer scene on uneven turf. Each episode draws bumps (static
//! spheres sunk into the table so a few millimetres stick out) and the ball–turf friction.

use rand::Rng;
use rapier3d::prelude::Vec2;

use crate::tasks::{bounded_soccer_sample, Layout};

/// Number of bumps per episode.
pub const BUMPS: usize = 8;
/// Bump protrusion range (m).
pub const BUMP_HEIGHT: (f32, f32) = (0.002, 0.006);
/// Ball–turf friction range.
pub const FRICTION: (f32, f32) = (0.4, 0.9);

pub(crate) fn sample(rng: &mut impl Rng) -> Layout {
    let mut layout = bounded_soccer_sample(rng);
    layout.friction = rng.gen_range(FRICTION.0..FRICTION.1);
    let ball = layout.object.truncate();
    while layout.bumps.len() < BUMPS {
        let p = Vec2::new(rng.gen_range(-0.2..0.2), rng.gen_range(0.5..1.0));
        let h = rng.gen_range(BUMP_HEIGHT.0..BUMP_HEIGHT.1);
        // Not under the ball's start, so it starts at rest.
        if (p - ball).length() > 0.06 {
            layout.bumps.push([p.x, p.y, h]);
        }
    }
    layout
}
