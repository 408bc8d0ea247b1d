//! `franka-fragile-push-wall`: fragile-push-wall's scene, failure rule and scripted route,
//! driven at 5 Hz by Cartesian-velocity actions.

use crate::control::Control;
use crate::scripted::MediumStyle;
use crate::tasks::{FragilePushWall, Task};

pub(crate) const TASK: Task = Task::new(
    "franka-fragile-push-wall",
    "Franka twin (5 Hz velocity): fragile push behind a wall",
    // Hand moves capped at 0.3, not the simulated task's 0.5: the 5 Hz twin's approach is a
    // smaller share of its episode (measured with `farl env rollout --policy medium`).
    &FragilePushWall {
        control: Control::Velocity,
        medium: MediumStyle {
            push_speed: 0.4,
            move_speed: 0.3,
            ..MediumStyle::DEFAULT
        },
    },
);
crate::register_task!(TASK);
