//! MetaWorld v2-style shaped reward (per step in [0, 10], 10 on success), built from
//! `tolerance` terms as in MetaWorld's `reward_utils`.

use rapier3d::prelude::Vector;

/// MetaWorld's `tolerance(x, bounds=(0, upper), margin, sigmoid="long_tail")` with
/// value_at_margin 0.1: 1 inside the bounds, decaying as 1/(1 + (d·s)²) outside.
pub fn tolerance(x: f32, upper: f32, margin: f32) -> f32 {
    if x <= upper {
        return 1.0;
    }
    if margin <= 0.0 {
        return 0.0;
    }
    const SCALE: f32 = 3.0; // sqrt(1/0.1 - 1)
    let d = (x - upper) / margin * SCALE;
    1.0 / (d * d + 1.0)
}

/// Episode constants of the reward: initial distances that set the margins.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardMargins {
    /// Initial fingertip–object distance.
    pub reach: f32,
    /// Initial object–goal distance.
    pub place: f32,
}

/// Fingertip centre (the "TCP") relative to the hand origin.
pub const TCP_OFFSET: Vector = Vector::new(0.0, 0.0, -0.03);

/// Shaped push reward: 2·reach + 6·in_place, +1 + in_place while the fingers are at the object,
/// 10 on success. `success_radius` is the task's success distance.
pub fn push_reward(
    hand: Vector,
    object: Vector,
    goal: Vector,
    margins: RewardMargins,
    success_radius: f32,
) -> (f32, bool) {
    let tcp = hand + TCP_OFFSET;
    let tcp_to_obj = (object - tcp).length();
    let obj_to_goal = (object - goal).truncate().length();
    if obj_to_goal <= success_radius {
        return (10.0, true);
    }
    let reach = tolerance(tcp_to_obj, 0.02, margins.reach);
    let in_place = tolerance(obj_to_goal, success_radius, margins.place);
    let mut r = 2.0 * reach + 6.0 * in_place;
    if tcp_to_obj < 0.05 {
        r += 1.0 + in_place;
    }
    (r.clamp(0.0, 10.0), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_is_one_inside_and_decays_outside() {
        assert_eq!(tolerance(0.01, 0.02, 0.3), 1.0);
        let at_margin = tolerance(0.32, 0.02, 0.3);
        assert!((at_margin - 0.1).abs() < 1e-5, "{at_margin}");
        assert!(tolerance(0.1, 0.02, 0.3) > tolerance(0.2, 0.02, 0.3));
    }

    #[test]
    fn push_reward_is_bounded_and_ten_on_success() {
        let m = RewardMargins { reach: 0.2, place: 0.2 };
        let goal = Vector::new(0.0, 0.85, 0.02);
        let (r, s) = push_reward(Vector::new(0.0, 0.8, 0.05), Vector::new(0.0, 0.84, 0.02), goal, m, 0.05);
        assert!(s && r == 10.0);
        let (r_far, s) = push_reward(Vector::new(0.3, 0.5, 0.3), Vector::new(0.0, 0.65, 0.02), goal, m, 0.05);
        assert!(!s && (0.0..10.0).contains(&r_far));
        let (r_near, _) = push_reward(Vector::new(0.0, 0.72, 0.05), Vector::new(0.0, 0.75, 0.02), goal, m, 0.05);
        assert!(r_near > r_far, "{r_near} vs {r_far}");
    }
}
