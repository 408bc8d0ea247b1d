//! `bounded-soccer`: a light ball dribbled into a goal net; leaving the boundary other than into
//! the net is a failure (DESIGN §4).

use rand::Rng;

use super::{object_and_goal, Layout, Rect, BALL};
use crate::scene::{Scene, SceneSpec, NET_BACK, NET_FRONT, NET_HALF_WIDTH};

/// The ball centre must stay inside, or inside the net. Narrower than DESIGN §4's
/// x ∈ [-0.18, 0.18], y ∈ [0.5, 0.98]: there the σ = 0.5 noisy expert lost the ball in only
/// 4-6% of episodes (a kicked ball either leaves by a lot or not at all); here 11%, with the
/// noiseless expert keeping at least 1.2 cm.
pub const BOUNDARY: Rect = Rect {
    x: (-0.15, 0.15),
    y: (0.55, 0.98),
};

/// The Franka twin keeps DESIGN §4's boundary: its 5 Hz expert on bumpy turf already passes
/// within 1.4 cm of it, and a narrower one made the noiseless expert fail.
pub const FRANKA_BOUNDARY: Rect = Rect {
    x: (-0.18, 0.18),
    y: (0.5, 0.98),
};

/// Ball–table friction (sim task); the ball rolls rather than slides.
pub(crate) const BALL_FRICTION: f32 = 0.6;
/// Linear and angular damping standing in for low rolling resistance: a ball rolling at
/// 0.3 m/s comes to rest after roughly 0.1 m.
pub(crate) const BALL_DAMPING: (f32, f32) = (2.0, 2.0);

pub(crate) fn scene(bumps: usize) -> SceneSpec {
    SceneSpec {
        object: BALL,
        object_friction: BALL_FRICTION,
        object_damping: BALL_DAMPING,
        obstacle: None,
        goal_net: true,
        bumps,
    }
}

pub(crate) fn sample(rng: &mut impl Rng) -> Layout {
    let r = BALL.radius();
    let (object, goal) = object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), r);
    Layout {
        object,
        goal,
        obstacle: None,
        bumps: Vec::new(),
        friction: BALL_FRICTION,
    }
}

/// Whether (x, y) is inside the goal net (the mouth counts as part of it).
pub(crate) fn in_net(layout: &Layout, x: f32, y: f32) -> bool {
    in_net_point(x, y, layout.goal)
}

/// Whether (x, y) is inside the net of a goal at `g`.
pub(crate) fn in_net_point(x: f32, y: f32, g: rapier3d::prelude::Vector) -> bool {
    (x - g.x).abs() <= NET_HALF_WIDTH && y >= g.y - NET_FRONT && y <= g.y + NET_BACK
}

pub(crate) fn failure(boundary: Rect, scene: &Scene, layout: &Layout) -> bool {
    let p = scene.object_pose().translation;
    !boundary.contains(p.x, p.y) && !in_net(layout, p.x, p.y)
}
