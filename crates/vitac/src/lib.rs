//! vitac: visual-tactile fusion perception for robotic grasping. The library
//! facade over the data layer (`vitac_data`), the simulator (`vitac_sim`) and
//! the models (`vitac_models`), and everything the `vitac` binary does:
//! simulation and its benchmark ([`simulate`]), dataset inspection
//! ([`inspect`]), contact sheets of single episodes ([`sheet`]) and the
//! other pictures ([`figure`], drawn with plotters), non-sensor baselines ([`baselines`]) and the quick
//! start ([`quickstart`]).

pub mod baselines;
pub mod batch;
pub mod bench;
pub mod compare;
pub mod eval;
pub mod experiment;
pub mod explain;
pub mod export;
pub mod figure;
pub mod inspect;
pub mod memory;
pub mod progress;
pub mod quickstart;
pub mod report;
pub mod runs;
pub mod sheet;
pub mod simulate;
pub mod threads;
pub mod train;
pub mod weights;

pub use vitac_data as data;
pub use vitac_models as models;
pub use vitac_sim as sim;
