//! A closed-loop trot for the ant: walk in a commanded direction, holding the heading.
//!
//! The legs move in diagonal pairs (legs 1 and 3, then 2 and 4) half a cycle apart, at phase
//! φ_k = φ + π·(k mod 2). Every control step sets a target angle per hinge and tracks it with a
//! PD law, c = k_p (q* − q) − k_d q̇, clipped to the controls' [−1, 1]:
//! * **ankle**: the stance bend |q*| = s while the foot is down, lifted towards l while
//!   sin φ_k > 0: |q*| = s − (s − l) · max(0, sin φ_k) (signed into the hinge's range);
//! * **hip**: q* = −(h · (u · t_k) + y · e) · cos φ_k, where u is the commanded direction in the
//!   torso's frame, t_k = ẑ × d_k the direction a positive hip angle moves leg k's foot, and e the
//!   heading error. The hip thus swings the lifted foot along u and pushes the planted one back,
//!   so the torso moves along u; the e term turns every planted foot the same way, which turns
//!   the torso back towards the held heading.
//!
//! The X-shaped ant walks equally well in every direction of its body frame, so the controller
//! never turns to face its goal: it holds the heading it started with.

use super::body::{ACTUATOR_JOINT, AntState, DT, FRAME_SKIP, JOINTS, LEG_DIRS};
use std::f32::consts::PI;

/// The trot's parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gait {
    /// Hip swing amplitude per unit of commanded direction, rad.
    pub hip: f32,
    /// Ankle bend of a planted leg, rad.
    pub stance: f32,
    /// Ankle bend at the top of a swing, rad (nearer the range's 30° end: the foot lifts).
    pub lift: f32,
    /// Steps per second of each leg pair, Hz.
    pub frequency: f32,
    /// Proportional gain, control units per rad.
    pub kp: f32,
    /// Derivative gain, control units per rad/s.
    pub kd: f32,
    /// Hip swing per radian of heading error, rad.
    pub yaw: f32,
}

impl Default for Gait {
    /// Chosen by searches on this machine (docs/environments.md, "The expert"): the pinpad
    /// expert on 1.75 m cells did best at 2.5 Hz, and under `--env ant`'s physics with these
    /// swing and bend angles both noise-free and with the controls' noise of D.
    fn default() -> Gait {
        Gait {
            hip: 0.45,
            stance: 0.8,
            lift: 0.6,
            frequency: 2.5,
            kp: 1.0,
            kd: 0.05,
            yaw: 0.5,
        }
    }
}

/// The torso's heading: its rotation about z, rad (from MuJoCo-order w, x, y, z).
pub fn yaw(orientation: [f32; 4]) -> f32 {
    let [w, x, y, z] = orientation;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// `a` wrapped into (−π, π].
pub fn wrap(a: f32) -> f32 {
    let a = (a + PI).rem_euclid(2.0 * PI) - PI;
    if a <= -PI { a + 2.0 * PI } else { a }
}

/// One walking ant's gait state: its phase and the heading it holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trot {
    /// The parameters.
    pub gait: Gait,
    /// φ, rad.
    pub phase: f32,
    /// The heading held, rad.
    pub heading: f32,
}

impl Trot {
    /// A trot that starts at phase `phase` and holds `heading`.
    pub fn new(gait: Gait, phase: f32, heading: f32) -> Trot {
        Trot {
            gait,
            phase,
            heading,
        }
    }

    /// The controls (MuJoCo's actuator order) of one control step that walk the ant along the
    /// world-frame direction `dir` (a unit vector; zero to tread on the spot), then advances the
    /// phase by one control step.
    pub fn controls(&mut self, state: &AntState, dir: [f32; 2]) -> [f32; JOINTS] {
        let g = self.gait;
        let psi = yaw(state.orientation);
        let (c, s) = (psi.cos(), psi.sin());
        let u = [c * dir[0] + s * dir[1], -s * dir[0] + c * dir[1]];
        let e = wrap(self.heading - psi).clamp(-0.5, 0.5);
        let mut target = [0.0f32; JOINTS];
        for (k, d) in LEG_DIRS.iter().enumerate() {
            let t = [-d[1] / 2f32.sqrt(), d[0] / 2f32.sqrt()];
            let phi = self.phase + if k % 2 == 0 { 0.0 } else { PI };
            let along = u[0] * t[0] + u[1] * t[1];
            target[2 * k] = -(g.hip * along + g.yaw * e) * phi.cos();
            let bend = g.stance - (g.stance - g.lift) * phi.sin().max(0.0);
            // Legs 1 and 4 bend down at positive ankle angles, legs 2 and 3 at negative ones.
            target[2 * k + 1] = if k == 0 || k == 3 { bend } else { -bend };
        }
        self.phase = wrap(self.phase + 2.0 * PI * g.frequency * DT * FRAME_SKIP as f32);
        std::array::from_fn(|a| {
            let j = ACTUATOR_JOINT[a];
            (g.kp * (target[j] - state.angles[j]) - g.kd * state.joint_vels[j]).clamp(-1.0, 1.0)
        })
    }
}
