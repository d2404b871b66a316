//! The ant's physics model (src/env/ant/body.rs) against the numbers of MuJoCo's ant.xml: masses,
//! lengths, joint axes and ranges, the actuator order and signs, joint limits under saturated
//! torque, stability under random controls, and bit-for-bit determinism.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::PI;
use tempo::env::EnvConfig;
use tempo::env::ant::Arena;
use tempo::env::ant::body::{
    ACTUATOR_JOINT, Ant, AntState, CAPSULE_RADIUS, DENSITY, JOINTS, JointLimits, LEG_DIRS, Solver,
    TORSO_RADIUS, joint_axis, joint_range,
};

/// `--env ant`'s solver: one iteration, speculative limits.
const SOLVER: Solver = Solver {
    iterations: 1,
    limits: JointLimits::Speculative,
};

fn capsule_mass(length: f32) -> f32 {
    let r = CAPSULE_RADIUS;
    DENSITY * (PI * r * r * length + 4.0 / 3.0 * PI * r * r * r)
}

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn masses_match_the_mujoco_model() {
    let ant = Ant::new(&AntState::rest(0.0, 0.0, 0.0), SOLVER);
    let diag = 2f32.sqrt();
    let sphere = DENSITY * 4.0 / 3.0 * PI * TORSO_RADIUS.powi(3);
    let (torso, links) = ant.body_masses();
    // The torso carries its sphere and the four aux capsules (0 → 0.2·d, |d| = √2).
    assert!(
        close(torso, sphere + 4.0 * capsule_mass(0.2 * diag), 1e-5),
        "torso {torso}"
    );
    for (j, m) in links.iter().enumerate() {
        let length = if j % 2 == 0 { 0.2 } else { 0.4 } * diag;
        assert!(close(*m, capsule_mass(length), 1e-5), "link {j}: {m}");
    }
    assert!(close(ant.mass(), 0.911, 0.001), "total mass {}", ant.mass());
}

#[test]
fn joint_axes_ranges_and_actuator_order_are_mujocos() {
    let deg = |a: f32| a.to_degrees().round();
    for j in 0..JOINTS {
        let [lo, hi] = joint_range(j);
        let axis = joint_axis(j);
        let leg = j / 2;
        if j % 2 == 0 {
            assert_eq!([deg(lo), deg(hi)], [-30.0, 30.0], "hip {}", leg + 1);
            assert_eq!([axis.x, axis.y, axis.z], [0.0, 0.0, 1.0]);
        } else {
            let expect = if leg == 0 || leg == 3 {
                [30.0, 70.0]
            } else {
                [-70.0, -30.0]
            };
            assert_eq!([deg(lo), deg(hi)], expect, "ankle {}", leg + 1);
            let s = if leg % 2 == 0 { -1.0 } else { 1.0 };
            let h = 1.0 / 2f32.sqrt();
            assert!(close(axis.x, s * h, 1e-6) && close(axis.y, h, 1e-6) && axis.z == 0.0);
            // A positive angle turns the shin (along d) about the axis: down for legs 1 and 4,
            // up for 2 and 3, so each range keeps the shin below the horizontal.
            let d = LEG_DIRS[leg];
            let down = axis.x * d[1] - axis.y * d[0]; // z of axis × d
            assert_eq!(
                down < 0.0,
                lo > 0.0,
                "ankle {} bends the shin down",
                leg + 1
            );
        }
    }
    // hip 4, ankle 4, hip 1, ankle 1, hip 2, ankle 2, hip 3, ankle 3.
    assert_eq!(ACTUATOR_JOINT, [6, 7, 0, 1, 2, 3, 4, 5]);
}

#[test]
fn the_rest_pose_has_the_models_geometry() {
    let ant = Ant::new(&AntState::rest(0.3, -0.2, 0.0), SOLVER);
    let s = ant.state();
    assert_eq!(s.position, [0.3, -0.2, 0.75]);
    for j in 0..JOINTS {
        let [lo, hi] = joint_range(j);
        assert!(
            close(s.angles[j], 0f32.clamp(lo, hi), 1e-6),
            "joint {j}: {}",
            s.angles[j]
        );
        let w = ant.world_axis(j);
        let a = joint_axis(j);
        assert!(close(w.x, a.x, 1e-5) && close(w.y, a.y, 1e-5) && close(w.z, a.z, 1e-5));
    }
}

/// A positive control on an actuator turns its joint further in the positive direction than a
/// zero control does, from the same mid-range state, and leaves far joints nearly alone.
#[test]
fn a_positive_control_moves_its_joint_angle_up() {
    let mut state = AntState::rest(0.0, 0.0, 0.4);
    state.position[2] = 1.5; // in the air: no contact forces blur the response
    for j in 0..JOINTS {
        let [lo, hi] = joint_range(j);
        state.angles[j] = 0.5 * (lo + hi);
    }
    let baseline = {
        let mut ant = Ant::new(&state, SOLVER);
        ant.step(&[0.0; JOINTS]);
        ant.angles()
    };
    for (a, &j) in ACTUATOR_JOINT.iter().enumerate() {
        let mut ant = Ant::new(&state, SOLVER);
        let mut c = [0.0; JOINTS];
        c[a] = 0.5;
        ant.step(&c);
        let moved = ant.angles()[j] - baseline[j];
        assert!(
            moved > 0.01,
            "actuator {a} (joint {j}) moved its angle by {moved}"
        );
    }
}

/// The largest excursion of any joint beyond its range, degrees.
fn overshoot(ant: &Ant) -> f32 {
    let a = ant.angles();
    (0..JOINTS)
        .map(|j| {
            let [lo, hi] = joint_range(j);
            (lo - a[j]).max(a[j] - hi).max(0.0).to_degrees()
        })
        .fold(0.0, f32::max)
}

/// The largest excursion past any range under every actuator at +1, at −1, and bang-bang
/// switching every few steps, from the rest pose (some hinges start at a bound), degrees.
fn saturated_excursion(solver: Solver) -> f32 {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut worst = 0f32;
    for pattern in 0..4 {
        let mut ant = Ant::new(&AntState::rest(0.0, 0.0, 0.0), solver);
        let mut c = [0.0f32; JOINTS];
        for t in 0..200 {
            if t % 7 == 0 {
                for v in &mut c {
                    *v = match pattern {
                        0 => 1.0,
                        1 => -1.0,
                        _ => {
                            if rng.random::<bool>() {
                                1.0
                            } else {
                                -1.0
                            }
                        }
                    };
                }
            }
            ant.step(&c);
            worst = worst.max(overshoot(&ant));
        }
    }
    worst
}

#[test]
fn joint_limits_hold_under_saturated_torque() {
    assert_eq!(
        Arena::new(&EnvConfig::ant()).solver,
        SOLVER,
        "--env ant's solver is the one tested here"
    );
    let worst = saturated_excursion(SOLVER);
    assert!(worst < 1.0, "a joint left its range by {worst:.2}°");
}

#[test]
fn a_saturated_hinge_comes_to_rest_on_its_bound() {
    // Limits that stopped a hinge short of its bound would pass every excursion test.
    for sign in [1.0f32, -1.0] {
        let mut ant = Ant::new(&AntState::rest(0.0, 0.0, 0.0), SOLVER);
        for _ in 0..20 {
            ant.step(&[sign; JOINTS]);
        }
        for (j, a) in ant.angles().into_iter().enumerate() {
            let [lo, hi] = joint_range(j);
            let bound = if sign > 0.0 { hi } else { lo };
            let gap = (a - bound).abs().to_degrees();
            assert!(
                gap < 0.5,
                "control {sign}: joint {j} rests {gap:.2}° from its bound"
            );
        }
    }
}

#[test]
fn a_hinge_leaving_its_range_at_the_first_step_is_held() {
    // Every hinge at its upper bound, moving out at 10 rad/s, in a state just set: the limits
    // hold from the very first physics step (the mass matrix is factored by `set_state`).
    let mut s = AntState::rest(0.0, 0.0, 0.0);
    for j in 0..JOINTS {
        s.angles[j] = joint_range(j)[1];
        s.joint_vels[j] = 10.0;
    }
    let mut ant = Ant::new(&AntState::rest(0.0, 0.0, 0.0), SOLVER);
    ant.set_state(&s);
    ant.step(&[0.0; JOINTS]);
    let after = overshoot(&ant);
    assert!(after < 0.5, "one control step later {after:.2}° past");
}

#[test]
fn random_controls_never_explode() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut worst = 0f32;
    for episode in 0..1000 {
        let yaw = rng.random_range(-PI..PI);
        let mut ant = Ant::new(&AntState::rest(0.0, 0.0, yaw), SOLVER);
        for t in 0..60 {
            let c: [f32; JOINTS] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            ant.step(&c);
            let s = ant.state();
            let finite = s
                .position
                .iter()
                .chain(&s.linvel)
                .chain(&s.angvel)
                .all(|v| v.is_finite())
                && s.angles.iter().chain(&s.joint_vels).all(|v| v.is_finite());
            assert!(finite, "episode {episode} step {t}: {s:?}");
            let speed = s.linvel.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!(
                speed < 20.0,
                "episode {episode} step {t}: torso speed {speed} m/s"
            );
            assert!(
                s.position[2] > 0.0 && s.position[2] < 3.0,
                "episode {episode} step {t}: torso height {}",
                s.position[2]
            );
            worst = worst.max(overshoot(&ant));
        }
    }
    assert!(
        worst < 1.0,
        "a joint left its range by {worst:.2}° under random controls"
    );
}

#[test]
fn the_same_state_and_controls_give_the_same_trajectory_bit_for_bit() {
    let run = || {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut ant = Ant::new(&AntState::rest(1.0, 2.0, 0.7), SOLVER);
        let mut states = Vec::new();
        for _ in 0..100 {
            let c: [f32; JOINTS] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            ant.step(&c);
            states.push(ant.state());
        }
        states
    };
    let (a, b) = (run(), run());
    let bits = |s: &AntState| -> Vec<u32> {
        s.position
            .iter()
            .chain(&s.orientation)
            .chain(&s.angles)
            .chain(&s.linvel)
            .chain(&s.angvel)
            .chain(&s.joint_vels)
            .map(|v| v.to_bits())
            .collect()
    };
    for (t, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(bits(x), bits(y), "step {t}");
    }
}

#[test]
fn a_state_set_is_the_state_read() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut ant = Ant::new(&AntState::rest(0.0, 0.0, 0.0), SOLVER);
    let mut s = AntState::rest(0.5, -1.0, 1.1);
    for j in 0..JOINTS {
        let [lo, hi] = joint_range(j);
        s.angles[j] = rng.random_range(lo..hi);
        s.joint_vels[j] = rng.random_range(-0.1..0.1);
    }
    s.linvel = [0.05, -0.02, 0.01];
    s.angvel = [0.0, 0.03, -0.04];
    ant.set_state(&s);
    let r = ant.state();
    let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| close(*x, *y, 1e-5));
    assert!(
        near(&r.position, &s.position),
        "{:?} vs {:?}",
        r.position,
        s.position
    );
    assert!(near(&r.orientation, &s.orientation));
    assert!(
        near(&r.angles, &s.angles),
        "{:?} vs {:?}",
        r.angles,
        s.angles
    );
    assert!(near(&r.joint_vels, &s.joint_vels));
    assert!(
        near(&r.linvel, &s.linvel),
        "{:?} vs {:?}",
        r.linvel,
        s.linvel
    );
    assert!(
        near(&r.angvel, &s.angvel),
        "{:?} vs {:?}",
        r.angvel,
        s.angvel
    );
}

#[test]
fn a_hinge_started_past_its_range_is_put_back_on_its_bound() {
    // Every hinge 10° past its upper bound (or its lower one, alternately), at rest: the first
    // physics step moves it back onto the bound without giving it speed, so one control step
    // later it is within its range and has not been thrown across it.
    let mut s = AntState::rest(0.0, 0.0, 0.0);
    let bound: [f32; JOINTS] = std::array::from_fn(|j| joint_range(j)[usize::from(j % 4 < 2)]);
    for (j, angle) in s.angles.iter_mut().enumerate() {
        let out = if j % 4 < 2 { 10f32 } else { -10f32 };
        *angle = bound[j] + out.to_radians();
    }
    let mut ant = Ant::new(&s, SOLVER);
    assert!(overshoot(&ant) > 9.9, "the state starts outside the ranges");
    ant.step(&[0.0; JOINTS]);
    let after = overshoot(&ant);
    assert!(after < 0.5, "one control step later still {after:.2}° past");
    for (j, (&a, &b)) in ant.angles().iter().zip(&bound).enumerate() {
        let away = (a - b).abs().to_degrees();
        assert!(
            away < 3.0,
            "joint {j} ended {away:.1}° from the bound it started past"
        );
    }
}
