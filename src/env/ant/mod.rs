//! Ant-pinpad (App. A.2): the classic MuJoCo ant on a plane divided into the cells of a
//! pinpad. [`body`] is the physics: the quadruped as a rapier multibody, stepped by torques.
//! docs/environments.md ("Ant-pinpad") describes the model and the choices the paper leaves open.

pub mod body;

pub use body::{Ant, AntState, Solver};
