//! `franka-fragile-push-wall`: fragile-push-wall's scene, failure rule and scripted route,
//! driven at 5 Hz by Cartesian-velocity actions.

use crate::control::Control;
use crate::tasks::{FragilePushWall, Task};

pub(crate) const TASK: Task = Task::new(
    "franka-fragile-push-wall",
    "Franka twin (5 Hz velocity): fragile push behind a wall",
    // σ = 0.3, not the simulated task's 0.4: the 5 Hz expert moves centimetres per step, so the
    // same noise costs it more (measured with `farl env rollout --policy expert --noise σ`).
    &FragilePushWall {
        control: Control::Velocity,
        medium_expert_noise: 0.3,
    },
);
crate::register_task!(TASK);
