//! The ROS 2 messages the node reads and writes, with their CDR layout and type hashes.
//! Field lists follow the `.msg` files of ROS 2 Jazzy (`builtin_interfaces/msg/Time`,
//! `std_msgs/msg/Header`, `std_msgs/msg/Float32`, `sensor_msgs/msg/Image`,
//! `sensor_msgs/msg/CompressedImage`).

use crate::cdr::{CdrError, CdrReader, CdrWriter};
use crate::rihs::{Field, TypeDescription, field_type as ft};

/// A ROS 2 message type: its names, its RIHS01 hash and its CDR encoding.
pub trait Message: Sized {
    /// `pkg/msg/Name`, as ROS tools print it.
    const TYPE_NAME: &'static str;
    /// The name rmw_zenoh puts in key expressions (the DDS-mangled one): `pkg::msg::dds_::Name_`.
    const DDS_TYPE_NAME: &'static str;
    /// `RIHS01_...`. A constant, so that nothing is hashed at run time; the tests recompute it
    /// from [`Message::description`].
    const TYPE_HASH: &'static str;

    /// The type's own description and those of every type it references.
    fn description() -> (TypeDescription, Vec<TypeDescription>);
    fn write(&self, w: &mut CdrWriter);
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// The CDR_LE bytes, encapsulation header included.
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::default();
        self.write(&mut w);
        w.finish()
    }

    fn decode(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let m = Self::read(&mut r)?;
        r.finish()?;
        Ok(m)
    }
}

const TIME: TypeDescription = TypeDescription {
    type_name: "builtin_interfaces/msg/Time",
    fields: &[Field::new("sec", ft::INT32), Field::new("nanosec", ft::UINT32)],
};

const HEADER: TypeDescription = TypeDescription {
    type_name: "std_msgs/msg/Header",
    fields: &[
        Field::nested("stamp", "builtin_interfaces/msg/Time"),
        Field::new("frame_id", ft::STRING),
    ],
};

/// `builtin_interfaces/msg/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// The current system time (what a camera driver stamps frames with).
    pub fn now() -> Self {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        }
    }
}

impl Message for Time {
    const TYPE_NAME: &'static str = "builtin_interfaces/msg/Time";
    const DDS_TYPE_NAME: &'static str = "builtin_interfaces::msg::dds_::Time_";
    const TYPE_HASH: &'static str = "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197";

    fn description() -> (TypeDescription, Vec<TypeDescription>) {
        (TIME, vec![])
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            sec: r.i32()?,
            nanosec: r.u32()?,
        })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Message for Header {
    const TYPE_NAME: &'static str = "std_msgs/msg/Header";
    const DDS_TYPE_NAME: &'static str = "std_msgs::msg::dds_::Header_";
    const TYPE_HASH: &'static str = "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01";

    fn description() -> (TypeDescription, Vec<TypeDescription>) {
        (HEADER, vec![TIME])
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            stamp: Time::read(r)?,
            frame_id: r.string()?,
        })
    }
}

/// `sensor_msgs/msg/Image`: `height` rows of `step` bytes each.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    /// `rgb8`, `bgr8`, `mono8`, ... (sensor_msgs/image_encodings.hpp).
    pub encoding: String,
    pub is_bigendian: u8,
    /// Bytes per row, padding included.
    pub step: u32,
    pub data: Vec<u8>,
}

impl Message for Image {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Image";
    const DDS_TYPE_NAME: &'static str = "sensor_msgs::msg::dds_::Image_";
    const TYPE_HASH: &'static str = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47";

    fn description() -> (TypeDescription, Vec<TypeDescription>) {
        const IMAGE: TypeDescription = TypeDescription {
            type_name: "sensor_msgs/msg/Image",
            fields: &[
                Field::nested("header", "std_msgs/msg/Header"),
                Field::new("height", ft::UINT32),
                Field::new("width", ft::UINT32),
                Field::new("encoding", ft::STRING),
                Field::new("is_bigendian", ft::UINT8),
                Field::new("step", ft::UINT32),
                Field::new("data", ft::UINT8 + ft::UNBOUNDED_SEQUENCE),
            ],
        };
        (IMAGE, vec![TIME, HEADER])
    }

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(&self.data);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?.to_vec(),
        })
    }
}

/// `sensor_msgs/msg/CompressedImage`: `format` is e.g. `jpeg` or `png` (image_transport writes
/// `"rgb8; jpeg compressed bgr8"`); `data` the encoded file.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

impl Message for CompressedImage {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CompressedImage";
    const DDS_TYPE_NAME: &'static str = "sensor_msgs::msg::dds_::CompressedImage_";
    const TYPE_HASH: &'static str = "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a";

    fn description() -> (TypeDescription, Vec<TypeDescription>) {
        const COMPRESSED: TypeDescription = TypeDescription {
            type_name: "sensor_msgs/msg/CompressedImage",
            fields: &[
                Field::nested("header", "std_msgs/msg/Header"),
                Field::new("format", ft::STRING),
                Field::new("data", ft::UINT8 + ft::UNBOUNDED_SEQUENCE),
            ],
        };
        (COMPRESSED, vec![TIME, HEADER])
    }

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.format);
        w.bytes(&self.data);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            format: r.string()?,
            data: r.bytes()?.to_vec(),
        })
    }
}

/// `std_msgs/msg/Float32`: the node's per-frame latency in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Float32 {
    pub data: f32,
}

impl Message for Float32 {
    const TYPE_NAME: &'static str = "std_msgs/msg/Float32";
    const DDS_TYPE_NAME: &'static str = "std_msgs::msg::dds_::Float32_";
    const TYPE_HASH: &'static str = "RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2";

    fn description() -> (TypeDescription, Vec<TypeDescription>) {
        const FLOAT32: TypeDescription = TypeDescription {
            type_name: "std_msgs/msg/Float32",
            fields: &[Field::new("data", ft::FLOAT)],
        };
        (FLOAT32, vec![])
    }

    fn write(&self, w: &mut CdrWriter) {
        w.f32(self.data);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self { data: r.f32()? })
    }
}
