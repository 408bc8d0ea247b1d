//! `bounded-push`: MetaWorld push with a boundary drawn on the table (DESIGN §4).

use rand::Rng;

use super::{object_and_goal, Layout, Rect, PUCK, PUCK_FRICTION};
use crate::scene::{Scene, SceneSpec};

/// The puck centre must stay inside. DESIGN §4's x∈[−0.15,0.15], y∈[0.55,0.95] shrunk by 2 cm
/// per side: at DESIGN's size the expert with σ = 0.5 action noise failed in only 8% of episodes
/// (below the 10–90% the benchmark needs); at this size the noiseless expert still keeps ≥ 1 cm.
pub const BOUNDARY: Rect = Rect {
    x: (-0.13, 0.13),
    y: (0.57, 0.93),
};

pub(super) fn scene() -> SceneSpec {
    SceneSpec {
        object: PUCK,
        object_friction: PUCK_FRICTION,
        object_damping: (0.0, 0.0),
        obstacle: None,
        goal_net: false,
        bumps: 0,
    }
}

pub(super) fn sample(rng: &mut impl Rng) -> Layout {
    let (object, goal) =
        object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
    Layout {
        object,
        goal,
        obstacle: None,
        bumps: Vec::new(),
        friction: PUCK_FRICTION,
    }
}

pub(super) fn failure(scene: &Scene) -> bool {
    let p = scene.object_pose().translation;
    !BOUNDARY.contains(p.x, p.y)
}
