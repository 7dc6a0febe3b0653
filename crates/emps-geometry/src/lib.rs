//! # emps-geometry: from CAD to particles
//!
//! The pre-processing stage of emps (METHOD.md section 8):
//!
//! 1. [`stl`]: read STL bytes (binary or ASCII, multi-solid, CRLF, misleading `solid` headers);
//! 2. [`mesh`]: weld corners, drop degenerate and duplicate triangles, find bodies, open and
//!    non-manifold edges, orient every body consistently and outward (cavities inward);
//! 3. [`voxelize`]: decide inside at lattice sample points (winding number, signed scanline, or
//!    parity) and return one particle per inside cell, on a global lattice;
//! 4. [`mass`]: volume, centre of mass and inertia of the mesh solid and of the particle set;
//! 5. [`tetrapod`] and [`shapes`]: the study's block and analytic shapes, as meshes.
//!
//! The crate does no file I/O: it works on bytes and values. Lengths are in whatever unit the
//! mesh has; the CLI converts to metres.

pub mod bvh;
pub mod mass;
pub mod mesh;
pub mod shapes;
pub mod stl;
pub mod tetrapod;
pub mod voxelize;

pub use bvh::{winding_number_brute_force, Bvh};
pub use mass::{mesh_mass_properties, particle_mass_properties, particle_mass_properties_of, MassProperties};
pub use mesh::{repair, Aabb, Mesh, MeshReport, RepairOptions};
pub use stl::{parse_stl, to_ascii_stl, to_binary_stl, Stl, StlFormat, StlParseError, Triangle};
pub use tetrapod::{tetrapod_mesh, TetrapodError, TetrapodParameters};
pub use voxelize::{voxelize, InsideMethod, Lattice, Placement, VoxelizeError, VoxelizeOptions, Voxels};

pub use glam::DVec3;
