//! vitac: visual-tactile fusion perception for robotic grasping. The library
//! facade over the data layer (`vitac_data`), the simulator (`vitac_sim`) and
//! the models (`vitac_models`), and everything the `vitac` binary does:
//! dataset inspection ([`inspect`]), contact sheets of single episodes
//! ([`sheet`]) and the small raster behind the PNG figures ([`raster`]).

pub mod inspect;
pub mod raster;
pub mod sheet;
