//! Message containers besides a single MCAP file: ROS 1 bags and rosbag2 folders. Each yields
//! the same [`McapItem`](super::mcap_reader::McapItem)s the MCAP reader yields (schemas, channels, then messages with their
//! serialized bytes), so the topic, message and payload layers above serve every container.

mod container;
pub mod ros1_bag;
pub mod rosbag2;

pub use container::MessageContainer;
