//! The classic MuJoCo ant (gym's `ant.xml`, the model of Ant-v2 … v5) as a rapier multibody.
//!
//! The model, in MuJoCo's units (metres, kilograms, seconds):
//! * a torso sphere of radius 0.25 with four "aux" capsules welded to it, each from the centre
//!   along d_k = (±1, ±1, 0) to 0.2·d_k (legs k = 1 … 4: d = (1,1), (−1,1), (−1,−1), (1,−1));
//! * per leg a thigh capsule 0 → 0.2·d_k behind a hip hinge about z (range ±30°), and a shin
//!   capsule 0 → 0.4·d_k behind an ankle hinge about (−1,1,0) (legs 1, 3) or (1,1,0) (legs 2,
//!   4), range [30°, 70°] (legs 1, 4) or [−70°, −30°] (legs 2, 3), so a positive ankle angle on
//!   legs 1 and 4 (negative on 2 and 3) bends the shin down;
//! * capsule radius 0.08, density 5 (total mass ≈ 0.911 kg), friction 1, no self-collision;
//! * armature 1 and damping 1 on every hinge; 8 torque actuators with gear 150 and controls
//!   clipped to [−1, 1], in MuJoCo's actuator order (hip 4, ankle 4, hip 1, ankle 1, hip 2,
//!   ankle 2, hip 3, ankle 3);
//! * gravity 9.81 m/s² down; a physics step of dt = 0.01 s, 5 physics steps per control step.
//!
//! Why a multibody: rapier's reduced-coordinate joints integrate the hinge angles themselves, so
//! armature and damping enter the mass matrix per degree of freedom exactly as in MuJoCo, and a
//! hinge never separates. (Impulse joints, which hold bodies together by constraints, explode
//! under 150 N·m on bodies of 40–70 g.) A motor torque is applied at every physics step as equal
//! and opposite torques about the hinge's world-space axis on the two bodies it joins; projected
//! through the multibody's Jacobian that is exactly a generalised force on that hinge and on no
//! other degree of freedom. The hinges' ranges are held by speculative impulses before each
//! physics step ([`JointLimits::Speculative`]), which keep them within 0.4° at one solver
//! iteration, where rapier's own limits are 2° past at four.
//!
//! Joint angles and velocities are in MuJoCo's `qpos` order (hip 1, ankle 1, …, hip 4, ankle 4);
//! [`ACTUATOR_JOINT`] maps an actuator to its joint. docs/environments.md ("Ant-pinpad")
//! describes the model and what differs from MuJoCo's soft contacts.

use rapier3d::math::DVector;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// Hinges (and actuators).
pub const JOINTS: usize = 8;
/// Torque of a control of 1, N·m (MuJoCo's `gear`).
pub const GEAR: f32 = 150.0;
/// Physics step, s.
pub const DT: f32 = 0.01;
/// Physics steps per control step (gym's `frame_skip`).
pub const FRAME_SKIP: usize = 5;
/// Height of the torso's centre in the model's rest pose, m.
pub const REST_HEIGHT: f32 = 0.75;
/// Torso sphere radius, m.
pub const TORSO_RADIUS: f32 = 0.25;
/// Radius of every capsule, m.
pub const CAPSULE_RADIUS: f32 = 0.08;
/// Density of every geometry, kg/m³.
pub const DENSITY: f32 = 5.0;
/// Armature of every hinge, kg·m² (reflected rotor inertia added to the mass matrix).
pub const ARMATURE: f32 = 1.0;
/// Viscous damping of every hinge, N·m·s/rad.
pub const DAMPING: f32 = 1.0;
/// Friction coefficient of every geometry and of the floor.
pub const FRICTION: f32 = 1.0;
/// Gravity, m/s².
pub const GRAVITY: f32 = 9.81;

/// The joint each actuator drives (MuJoCo's actuator order: hip 4, ankle 4, hip 1, ankle 1, …),
/// as an index into the joint order hip 1, ankle 1, …, hip 4, ankle 4.
pub const ACTUATOR_JOINT: [usize; JOINTS] = [6, 7, 0, 1, 2, 3, 4, 5];

/// Direction of leg k (k = 0 … 3 for MuJoCo's legs 1 … 4) in the torso's plane.
pub const LEG_DIRS: [[f32; 2]; 4] = [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]];

/// Limits of joint j (in the joint order), radians.
pub fn joint_range(j: usize) -> [f32; 2] {
    let deg = |a: f32| a.to_radians();
    let leg = j / 2;
    if j.is_multiple_of(2) {
        [deg(-30.0), deg(30.0)]
    } else if leg == 0 || leg == 3 {
        [deg(30.0), deg(70.0)]
    } else {
        [deg(-70.0), deg(-30.0)]
    }
}

/// Axis of joint j in the torso's frame at the rest pose (unit).
pub fn joint_axis(j: usize) -> Vector {
    if j.is_multiple_of(2) {
        return Vector::Z;
    }
    let axis = match j / 2 {
        0 | 2 => Vector::new(-1.0, 1.0, 0.0),
        _ => Vector::new(1.0, 1.0, 0.0),
    };
    axis.normalize()
}

/// Solver settings of the simulation (the model itself is fixed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Solver {
    /// rapier's solver iterations (substeps) per physics step (its default is 4).
    pub iterations: usize,
    /// How the hinges' ranges are held.
    pub limits: JointLimits,
}

/// How the hinges' ranges are held (docs/environments.md, "Joint limits").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointLimits {
    /// Impulses before each physics step that land a hinge about to cross a bound on it
    /// ([`Ant`]'s `limit_lookahead`): within 0.4° at one solver iteration.
    Speculative,
    /// rapier's multibody limits, which engage once a hinge has crossed: 6° past at one
    /// iteration, 2° at four.
    Rapier,
}

/// A full state in MuJoCo's generalised coordinates.
#[derive(Clone, Debug, PartialEq)]
pub struct AntState {
    /// Torso centre x, y, z, m.
    pub position: [f32; 3],
    /// Torso orientation as a unit quaternion w, x, y, z (MuJoCo's order).
    pub orientation: [f32; 4],
    /// Hinge angles in the joint order, radians.
    pub angles: [f32; JOINTS],
    /// Torso linear velocity in the world frame, m/s.
    pub linvel: [f32; 3],
    /// Torso angular velocity in the world frame, rad/s.
    pub angvel: [f32; 3],
    /// Hinge angular velocities in the joint order, rad/s.
    pub joint_vels: [f32; JOINTS],
}

/// Floats of an [`AntState`] laid flat: position, orientation, angles, linear and angular
/// velocity, hinge velocities (how datasets store states).
pub const STATE_DIM: usize = 3 + 4 + JOINTS + 3 + 3 + JOINTS;

impl AntState {
    /// The state laid flat, in [`STATE_DIM`] floats.
    pub fn to_flat(&self) -> [f32; STATE_DIM] {
        let mut out = [0.0; STATE_DIM];
        let parts = self
            .position
            .iter()
            .chain(&self.orientation)
            .chain(&self.angles)
            .chain(&self.linvel)
            .chain(&self.angvel)
            .chain(&self.joint_vels);
        for (o, v) in out.iter_mut().zip(parts) {
            *o = *v;
        }
        out
    }

    /// The state of [`AntState::to_flat`]'s layout.
    pub fn from_flat(flat: &[f32]) -> AntState {
        assert_eq!(
            flat.len(),
            STATE_DIM,
            "a flat ant state has {STATE_DIM} floats"
        );
        let mut at = 0;
        let mut take = |n: usize| {
            at += n;
            &flat[at - n..at]
        };
        AntState {
            position: take(3).try_into().expect("3"),
            orientation: take(4).try_into().expect("4"),
            angles: take(JOINTS).try_into().expect("JOINTS"),
            linvel: take(3).try_into().expect("3"),
            angvel: take(3).try_into().expect("3"),
            joint_vels: take(JOINTS).try_into().expect("JOINTS"),
        }
    }

    /// The ant standing still at (x, y), height [`REST_HEIGHT`], turned by `yaw` about z, with
    /// every hinge at the point of its range nearest 0.
    pub fn rest(x: f32, y: f32, yaw: f32) -> AntState {
        let q = Rotation::from_rotation_z(yaw);
        AntState {
            position: [x, y, REST_HEIGHT],
            orientation: [q.w, q.x, q.y, q.z],
            angles: std::array::from_fn(|j| {
                let [lo, hi] = joint_range(j);
                0f32.clamp(lo, hi)
            }),
            linvel: [0.0; 3],
            angvel: [0.0; 3],
            joint_vels: [0.0; JOINTS],
        }
    }
}

/// One simulated ant on a flat floor (its own rapier world, so episodes never interact and a
/// fresh episode starts from a fresh solver state).
pub struct Ant {
    world: PhysicsWorld,
    torso: RigidBodyHandle,
    /// The body behind each hinge, and the body in front of it, in the joint order.
    child: [RigidBodyHandle; JOINTS],
    parent: [RigidBodyHandle; JOINTS],
    /// Each hinge's axis in its child body's frame.
    local_axis: [Vector; JOINTS],
    /// The ant's multibody, each hinge's link in it, and its degree of freedom in the
    /// multibody's generalised coordinates (the free torso's six come first).
    multibody: MultibodyIndex,
    links: [usize; JOINTS],
    dofs: [usize; JOINTS],
    limits: JointLimits,
    scratch: LimitScratch,
}

/// A hinge the next step would carry past a bound, and its impulse so far.
struct Active {
    dof: usize,
    /// The velocity that lands it on the bound in one step, rad/s.
    target: f32,
    upper: bool,
    impulse: f32,
}

/// Buffers of [`Ant::limit_lookahead`], kept between steps.
struct LimitScratch {
    predicted: DVector,
    displacement: DVector,
    /// Column `k` of A⁻¹ at the k-th active hinge's degree of freedom.
    columns: Vec<DVector>,
    active: Vec<Active>,
}

/// Floor colliders are in group 1, the ant's in group 2: the ant touches the floor only, never
/// itself (MuJoCo's ant sets `conaffinity = 0` on its geometries).
const FLOOR: Group = Group::GROUP_1;
const BODY: Group = Group::GROUP_2;

impl Ant {
    /// Builds the ant in `state` (hinge angles outside their ranges are kept: the limits put
    /// them back at the first step).
    pub fn new(state: &AntState, solver: Solver) -> Ant {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -GRAVITY);
        world.integration_parameters.dt = DT;
        world.integration_parameters.num_solver_iterations = solver.iterations.max(1);

        let floor_groups = InteractionGroups::new(FLOOR, BODY, InteractionTestMode::And);
        let body_groups = InteractionGroups::new(BODY, FLOOR, InteractionTestMode::And);
        world.insert(
            RigidBodyBuilder::fixed(),
            ColliderBuilder::halfspace(rapier3d::na::Unit::new_unchecked(Vector::Z))
                .friction(FRICTION)
                .collision_groups(floor_groups),
        );
        let capsule = |from: Vector, to: Vector| {
            ColliderBuilder::capsule_from_endpoints(from, to, CAPSULE_RADIUS)
                .density(DENSITY)
                .friction(FRICTION)
                .collision_groups(body_groups)
        };

        // Built at the rest frame (torso at the origin, unrotated, every hinge at 0), then posed.
        let torso = world.insert_body(RigidBodyBuilder::dynamic());
        world.insert_collider(
            ColliderBuilder::ball(TORSO_RADIUS)
                .density(DENSITY)
                .friction(FRICTION)
                .collision_groups(body_groups),
            Some(torso),
        );
        let mut child = [torso; JOINTS];
        let mut parent = [torso; JOINTS];
        for (leg, [dx, dy]) in LEG_DIRS.iter().enumerate() {
            let d = Vector::new(*dx, *dy, 0.0);
            world.insert_collider(capsule(Vector::ZERO, 0.2 * d), Some(torso));
            let thigh = world.insert_body(RigidBodyBuilder::dynamic().translation(0.2 * d));
            world.insert_collider(capsule(Vector::ZERO, 0.2 * d), Some(thigh));
            let shin = world.insert_body(RigidBodyBuilder::dynamic().translation(0.4 * d));
            world.insert_collider(capsule(Vector::ZERO, 0.4 * d), Some(shin));
            for (j, (from, to, anchor)) in [(torso, thigh, 0.2 * d), (thigh, shin, 0.2 * d)]
                .into_iter()
                .enumerate()
                .map(|(i, (a, b, p))| (2 * leg + i, (a, b, p)))
            {
                let mut joint = RevoluteJointBuilder::new(joint_axis(j))
                    .local_anchor1(anchor)
                    .local_anchor2(Vector::ZERO)
                    .contacts_enabled(false);
                if solver.limits == JointLimits::Rapier {
                    joint = joint.limits(joint_range(j));
                }
                world
                    .insert_multibody_joint(from, to, joint)
                    .expect("the ant's joints form a tree");
                parent[j] = from;
                child[j] = to;
            }
        }
        let local_axis = std::array::from_fn(joint_axis);
        let joints = &world.multibody_joints;
        let multibody = joints
            .rigid_body_link(torso)
            .expect("the torso is the multibody's root")
            .multibody;
        let links = child.map(|h| joints.rigid_body_link(h).expect("a leg link").id);
        let mb = joints
            .get_multibody(multibody)
            .expect("the ant's multibody");
        let dofs = links.map(|l| mb.link(l).expect("a leg link").assembly_id());
        let ndofs = mb.ndofs();
        let mut ant = Ant {
            world,
            torso,
            child,
            parent,
            local_axis,
            multibody,
            links,
            dofs,
            limits: solver.limits,
            scratch: LimitScratch {
                predicted: DVector::zeros(ndofs),
                displacement: DVector::zeros(ndofs),
                columns: vec![DVector::zeros(ndofs); JOINTS],
                active: Vec::with_capacity(JOINTS),
            },
        };
        ant.configure_multibody();
        ant.set_state(state);
        ant
    }

    fn multibody(&self) -> &Multibody {
        self.world
            .multibody_joints
            .get_multibody(self.multibody)
            .expect("the ant's multibody")
    }

    /// Armature and damping on every hinge, none on the torso's free joint; no self-contacts.
    fn configure_multibody(&mut self) {
        let dofs = self.dofs;
        let mb = self
            .world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .expect("the ant's multibody");
        mb.set_self_contacts_enabled(false);
        mb.damping_mut().fill(0.0);
        mb.armature_mut().fill(0.0);
        for &d in &dofs {
            mb.damping_mut()[d] = DAMPING;
            mb.armature_mut()[d] = ARMATURE;
        }
    }

    /// Moves the ant to `state` (pose, hinge angles, velocities).
    pub fn set_state(&mut self, state: &AntState) {
        let [w, x, y, z] = state.orientation;
        let rotation = Rotation::from_xyzw(x, y, z, w).normalize();
        let [px, py, pz] = state.position;
        let pose = Pose::from_parts(Vector::new(px, py, pz), rotation);
        self.world.bodies[self.torso].set_position(pose, true);
        let dofs = self.dofs;
        let current = self.angles();
        let bodies = &mut self.world.bodies;
        let mb = self
            .world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .expect("the ant's multibody");
        mb.forward_kinematics(bodies, true);
        let mut disp = vec![0.0; mb.ndofs()];
        for (j, &d) in dofs.iter().enumerate() {
            disp[d] = state.angles[j] - current[j];
        }
        mb.apply_displacements(&disp);
        mb.forward_kinematics(bodies, false);
        {
            let mut v = mb.generalized_velocity_mut();
            v.fill(0.0);
            for (j, &d) in dofs.iter().enumerate() {
                v[d] = state.joint_vels[j];
            }
            // The free root's velocities: linear of the torso's centre, then angular, world frame.
            for i in 0..3 {
                v[i] = state.linvel[i];
                v[3 + i] = state.angvel[i];
            }
        }
        mb.update_rigid_bodies(bodies, true);
        // Factor the mass matrix at this pose (rapier otherwise does so only inside a step), so
        // the speculative limits hold from the first step on.
        mb.dof_inverse_inertia(bodies);
    }

    /// Hinge angles in the joint order, radians.
    pub fn angles(&self) -> [f32; JOINTS] {
        let mb = self.multibody();
        self.links
            .map(|l| mb.link(l).expect("a leg link").joint().coords()[3])
    }

    /// Hinge angular velocities in the joint order, rad/s.
    pub fn joint_vels(&self) -> [f32; JOINTS] {
        let mb = self.multibody();
        let v = mb.generalized_velocity();
        self.dofs.map(|d| v[d])
    }

    /// The full state in MuJoCo's coordinates.
    pub fn state(&self) -> AntState {
        let torso = &self.world.bodies[self.torso];
        let p = torso.translation();
        let q = torso.rotation();
        // The free root's generalised velocity: the torso's linear velocity (its centre is its
        // centre of mass), then its angular velocity, both in the world frame.
        let v = self.multibody().generalized_velocity();
        AntState {
            position: [p.x, p.y, p.z],
            orientation: [q.w, q.x, q.y, q.z],
            angles: self.angles(),
            linvel: [v[0], v[1], v[2]],
            angvel: [v[3], v[4], v[5]],
            joint_vels: self.joint_vels(),
        }
    }

    /// Torso centre, m.
    pub fn position(&self) -> [f32; 3] {
        let p = self.world.bodies[self.torso].translation();
        [p.x, p.y, p.z]
    }

    /// Total mass, kg.
    pub fn mass(&self) -> f32 {
        std::iter::once(self.torso)
            .chain(self.child)
            .map(|h| self.world.bodies[h].mass())
            .sum()
    }

    /// Mass of the torso (sphere and aux capsules) and of each hinge's child body, kg.
    pub fn body_masses(&self) -> (f32, [f32; JOINTS]) {
        let m = |h: RigidBodyHandle| self.world.bodies[h].mass();
        (m(self.torso), self.child.map(m))
    }

    /// World-space axis of joint j (unit).
    pub fn world_axis(&self, j: usize) -> Vector {
        *self.world.bodies[self.child[j]].rotation() * self.local_axis[j]
    }

    /// One control step: `controls` (MuJoCo's actuator order) clipped to [−1, 1], times
    /// [`GEAR`], held for [`FRAME_SKIP`] physics steps.
    pub fn step(&mut self, controls: &[f32]) {
        assert_eq!(controls.len(), JOINTS, "one control per actuator");
        let mut torque = [0.0; JOINTS];
        for (a, &c) in controls.iter().enumerate() {
            let c = if c.is_nan() { 0.0 } else { c.clamp(-1.0, 1.0) };
            torque[ACTUATOR_JOINT[a]] = GEAR * c;
        }
        for _ in 0..FRAME_SKIP {
            self.physics_step(&torque);
        }
    }

    /// One physics step with hinge torques `torque` (joint order, N·m).
    fn physics_step(&mut self, torque: &[f32; JOINTS]) {
        self.world.bodies[self.torso].reset_torques(false);
        for h in self.child {
            self.world.bodies[h].reset_torques(false);
        }
        for (j, &t) in torque.iter().enumerate() {
            let axis = self.world_axis(j);
            self.world.bodies[self.child[j]].add_torque(t * axis, true);
            self.world.bodies[self.parent[j]].add_torque(-t * axis, true);
        }
        if self.limits == JointLimits::Speculative {
            self.limit_lookahead(torque);
        }
        self.world.step();
    }

    /// The joint limits, held before each physics step: a hinge past its bound is moved back
    /// onto it, and a generalised impulse stops every hinge the step would carry past its range
    /// at the range's end.
    ///
    /// rapier's own multibody limits engage only once a hinge has crossed its bound, so one
    /// physics step at the hinge's speed ω carries it ω·dt past (6° at one solver iteration, and
    /// still 2° at four, 2.9× the cost). These limits are speculative instead, as speculative
    /// contacts are:
    /// 1. a hinge past its bound (an initial state, or what step 2 left out) is put back onto
    ///    it, a position correction that adds no velocity, as rapier's stabilisation is;
    /// 2. the step's velocity is predicted as v⁺ = v + dt·A⁻¹(τ − D v), with A the multibody's
    ///    augmented mass (mass matrix M̃ with armature, plus dt·damping; rapier factored it at
    ///    the previous step, or [`Ant::set_state`] at this pose), τ the hinge torques and D the
    ///    hinge damping (gravity, contacts and Coriolis terms are small beside 150 N·m and are
    ///    left to the step);
    /// 3. for the hinges whose predicted angle q + dt·v⁺ leaves [lo, hi], projected
    ///    Gauss–Seidel finds impulses λ on those degrees of freedom that land each on its bound,
    ///    λ ≤ 0 at an upper bound and ≥ 0 at a lower one (a limit only pushes), through the
    ///    columns of A⁻¹, so the torso and the other legs take the reaction;
    /// 4. the velocity changes by M̃⁻¹λ, which rapier's step (damping it by dt·A⁻¹D once more)
    ///    turns into the A⁻¹λ that step 3 solved for; M̃⁻¹ ≈ A⁻¹ + dt·A⁻¹DA⁻¹ to first order.
    ///
    /// docs/environments.md, "Joint limits", has the measured excursions.
    fn limit_lookahead(&mut self, torque: &[f32; JOINTS]) {
        /// Gauss–Seidel sweeps over the active hinges (they couple only through the torso).
        const SWEEPS: usize = 4;
        let mut angles = self.angles();
        let dofs = self.dofs;
        let scratch = &mut self.scratch;
        let mb = self
            .world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .expect("the ant's multibody");

        // 1. Back onto the bound.
        let displacement = &mut scratch.displacement;
        displacement.fill(0.0);
        let mut moved = false;
        for (j, &d) in dofs.iter().enumerate() {
            let [lo, hi] = joint_range(j);
            let held = angles[j].clamp(lo, hi);
            if held != angles[j] {
                displacement[d] = held - angles[j];
                angles[j] = held;
                moved = true;
            }
        }
        if moved {
            // The links' poses follow at the step's start, which runs forward kinematics from
            // the joint coordinates (this step's contacts are found at the pose before).
            mb.apply_displacements(displacement.as_slice());
        }

        // 2. The step's velocity without limits.
        let lu = mb.inv_augmented_mass();
        let damping = mb.damping();
        let v = mb.generalized_velocity();
        let predicted = &mut scratch.predicted;
        predicted.fill(0.0);
        for (j, &d) in dofs.iter().enumerate() {
            predicted[d] = DT * (torque[j] - damping[d] * v[d]);
        }
        lu.solve_mut(predicted);
        *predicted += v;

        // 3. The impulses that land the hinges it carries past a bound on that bound.
        scratch.active.clear();
        for (j, &d) in dofs.iter().enumerate() {
            let [lo, hi] = joint_range(j);
            let next = angles[j] + DT * predicted[d];
            let (bound, upper) = if next > hi {
                (hi, true)
            } else if next < lo {
                (lo, false)
            } else {
                continue;
            };
            let column = &mut scratch.columns[scratch.active.len()];
            column.fill(0.0);
            column[d] = 1.0;
            lu.solve_mut(column);
            scratch.active.push(Active {
                dof: d,
                target: (bound - angles[j]) / DT,
                upper,
                impulse: 0.0,
            });
        }
        if scratch.active.is_empty() {
            return;
        }
        for _ in 0..SWEEPS {
            for (a, column) in scratch.active.iter_mut().zip(&scratch.columns) {
                let wanted = a.impulse + (a.target - predicted[a.dof]) / column[a.dof];
                let wanted = if a.upper {
                    wanted.min(0.0)
                } else {
                    wanted.max(0.0)
                };
                predicted.axpy(wanted - a.impulse, column, 1.0);
                a.impulse = wanted;
            }
        }

        // 4. Δv = M̃⁻¹λ ≈ w + dt·A⁻¹D w, w = A⁻¹λ; rapier's step starts from the generalised
        // velocities (the bodies' own are derived from them).
        let w = &mut scratch.predicted;
        w.fill(0.0);
        for (a, column) in scratch.active.iter().zip(&scratch.columns) {
            w.axpy(a.impulse, column, 1.0);
        }
        let damped = &mut scratch.displacement;
        damped.fill(0.0);
        for &d in &dofs {
            damped[d] = DT * damping[d] * w[d];
        }
        lu.solve_mut(damped);
        let mut v = mb.generalized_velocity_mut();
        v += &*w;
        v += &*damped;
    }
}
