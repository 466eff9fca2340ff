//! A ROS 2 segmentation node that needs no ROS install: it speaks rmw_zenoh's wire conventions
//! (key expressions, liveliness tokens, attachments) over a plain Zenoh session and encodes
//! the messages itself in CDR, so a ROS 2 Jazzy system running `rmw_zenoh_cpp` sees it as an
//! ordinary node. See docs/deployment.md.

pub mod bench;
pub mod camera;
pub mod cdr;
pub mod graph;
pub mod msg;
pub mod node;
pub mod rihs;
pub mod rmw;
pub mod session;

pub use graph::{RosContext, RosNode};
pub use msg::{CompressedImage, Float32, Header, Image, Message, Time};
pub use node::{NodeOptions, Segmenter, Stats};
