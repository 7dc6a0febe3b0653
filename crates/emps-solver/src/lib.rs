//! # emps-solver: the Explicit MPS method
//!
//! The solve stage of emps, implementing METHOD.md sections 2 to 6 with no I/O:
//!
//! - [`kernel`]: weight functions and reference values n0, n0_grad, lambda0;
//! - [`neighbours`]: cell grid with particles sorted by cell;
//! - [`viscosity`], [`collision`], [`number_density`], [`pressure_gradient`]: the operators of
//!   the six-step order, one module each;
//! - [`wall_pressure`]: wall, dummy and body pressures extrapolated from the fluid; [`slip`]:
//!   free-slip walls (wall normals from the boundary lattice);
//! - [`instruments`]: water level, pressure, velocity and loads read off the state;
//! - [`gate`]: walls with prescribed motion (the gate, wave makers), [`waves`]: wave theory,
//!   [`damping`]: absorbing zones; [`scene`]: building particles on the global lattice;
//! - [`simulation`]: [`Simulation::advance`], one time step as a list of stages over a
//!   [`State`]; [`backend`]: the [`Backend`] that runs them, [`cpu`] for one process and
//!   [`split`] for one rank of a case split over several; [`domain`]: the slabs, halos and the
//!   [`Comm`] seam that MPI plugs into.
//!
//! Results are bitwise independent of the number of threads: every per-particle sum runs over its
//! neighbours in a fixed order, and reductions use fixed chunks.

pub mod armour;
pub mod backend;
pub mod collision;
pub mod cpu;
pub mod damping;
pub mod domain;
pub mod gate;
pub mod initial;
pub mod instruments;
pub mod kernel;
pub mod neighbours;
pub mod number_density;
pub mod params;
pub mod particles;
pub mod pressure_gradient;
pub mod rigid_body;
pub mod scene;
pub mod simulation;
pub mod slip;
pub mod split;
pub mod viscosity;
pub mod wall_pressure;
pub mod waves;

pub use backend::{Backend, Setup, State};
pub use damping::Damping;
pub use domain::{Aborted, Comm, LocalComm};
pub use gate::{Gate, Motion, Paddle, Signal};
pub use kernel::ReferenceValues;
pub use neighbours::Filter;
pub use params::{GradientForm, ParameterError, Parameters, WallPressure};
pub use particles::{Kind, Particles};
pub use rigid_body::{ContactModel, RigidBody, TangentialSpring};
pub use scene::{build_dry_scene, build_scene, BodySpec, Box3, GateSpec, SceneError, SceneReport, SceneSpec, SolidSpec, TankSpec};
pub use simulation::{CommStats, Diagnostics, GridState, SetupError, Simulation, StageTimers, StepError};
pub use slip::WallSlip;
