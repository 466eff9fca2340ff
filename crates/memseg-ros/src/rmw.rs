//! rmw_zenoh's wire conventions (ROS 2 Jazzy and later), so that a stock ROS 2 system running
//! `RMW_IMPLEMENTATION=rmw_zenoh_cpp` sees this process as ROS nodes.
//!
//! Learnt from ros2/rmw_zenoh's `rmw_zenoh_cpp/src/detail/`: `liveliness_utils.cpp` (the topic
//! key expression, the liveliness token layout, the QoS string, name mangling, the GID),
//! `attachment_helpers.cpp` (the per-message attachment), `rmw_publisher_data.cpp` and
//! `rmw_node_data.cpp` (which ids go where), `qos.cpp` (rmw_zenoh's QoS defaults), and
//! zenoh-cpp's `include/zenoh/api/ext/serialization.hxx` (how `std::array` is serialised).

/// The admin space every liveliness token lives under.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// rmw_zenoh's GIDs are 16 bytes (`RMW_GID_STORAGE_SIZE` on Jazzy).
pub const GID_LEN: usize = 16;

/// Strips one leading and one trailing `/`, as rmw_zenoh's `strip_slashes` does.
fn strip_slashes(s: &str) -> &str {
    let s = s.strip_prefix('/').unwrap_or(s);
    s.strip_suffix('/').unwrap_or(s)
}

/// The key expression data travels on: `<domain>/<topic without the outer slashes>/<dds type
/// name>/<type hash>`, e.g. `0/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d...`.
pub fn topic_key_expr(domain: u32, topic: &str, dds_type: &str, type_hash: &str) -> String {
    format!("{domain}/{}/{dds_type}/{type_hash}", strip_slashes(topic))
}

/// Liveliness tokens cannot hold `/` inside a component: rmw_zenoh writes `%` instead.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reliability {
    Reliable,
    BestEffort,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Durability {
    TransientLocal,
    Volatile,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum History {
    KeepLast(usize),
    KeepAll,
}

/// The QoS policies a liveliness token advertises. Deadline, lifespan and liveliness are always
/// the defaults here (infinite, infinite, automatic), which rmw_zenoh writes as empty fields.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub reliability: Reliability,
    pub durability: Durability,
    pub history: History,
}

impl Qos {
    /// `rclcpp::SensorDataQoS()`: best effort, volatile, keep last 5. What camera drivers use.
    pub const SENSOR_DATA: Qos = Qos {
        reliability: Reliability::BestEffort,
        durability: Durability::Volatile,
        history: History::KeepLast(5),
    };

    /// Reliable, volatile, keep last `depth`.
    pub const fn reliable(depth: usize) -> Qos {
        Qos {
            reliability: Reliability::Reliable,
            durability: Durability::Volatile,
            history: History::KeepLast(depth),
        }
    }

    /// rmw_zenoh's `qos_to_keyexpr`: `<reliability>:<durability>:<history>,<depth>:<deadline
    /// s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>`, where a value equal to
    /// rmw_zenoh's default (reliable, volatile, keep last, depth 42, infinite durations,
    /// automatic liveliness) is left empty. Enum values are those of `rmw/types.h`.
    pub fn to_key_expr(&self) -> String {
        let reliability = match self.reliability {
            Reliability::Reliable => "",
            Reliability::BestEffort => "2",
        };
        let durability = match self.durability {
            Durability::TransientLocal => "1",
            Durability::Volatile => "",
        };
        let (history, depth) = match self.history {
            History::KeepLast(42) => ("", String::new()),
            History::KeepLast(d) => ("", d.to_string()),
            History::KeepAll => ("2", String::new()),
        };
        format!("{reliability}:{durability}:{history},{depth}:,:,:,,")
    }
}

/// What a liveliness token announces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EntityKind {
    Node,
    Publisher,
    Subscription,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// A node's identity in the graph.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeId {
    pub domain: u32,
    /// The Zenoh session id as Zenoh prints it (lowercase hex).
    pub zid: String,
    /// The node's number within its session (rmw_zenoh counts nodes and entities per context).
    pub nid: usize,
    /// Security enclave, `/` by default.
    pub enclave: String,
    /// Namespace, `/` for the root.
    pub namespace: String,
    pub name: String,
}

/// A publisher's or subscription's topic.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TopicInfo {
    /// Fully qualified, e.g. `/memseg/labels`.
    pub name: String,
    pub dds_type: String,
    pub type_hash: String,
    pub qos: Qos,
}

/// The liveliness token key: `@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/
/// <namespace>/<node>[/<topic>/<dds type>/<type hash>/<qos>]`, every name mangled (`/` to `%`).
/// For the node itself `id == nid`.
pub fn liveliness_key(node: &NodeId, id: usize, kind: EntityKind, topic: Option<&TopicInfo>) -> String {
    let mut key = format!(
        "{ADMIN_SPACE}/{}/{}/{}/{id}/{}/{}/{}/{}",
        node.domain,
        node.zid,
        node.nid,
        kind.code(),
        mangle(&node.enclave),
        mangle(&node.namespace),
        mangle(&node.name)
    );
    if let Some(t) = topic {
        key.push_str(&format!(
            "/{}/{}/{}/{}",
            mangle(&t.name),
            mangle(&t.dds_type),
            mangle(&t.type_hash),
            t.qos.to_key_expr()
        ));
    }
    key
}

/// An entity's GID: XXH3-128 of its liveliness key, the low 64 bits then the high 64 bits, each
/// in little-endian byte order (rmw_zenoh memcpys them on a little-endian host).
pub fn gid(liveliness_key: &str) -> [u8; GID_LEN] {
    xxhash_rust::xxh3::xxh3_128(liveliness_key.as_bytes()).to_le_bytes()
}

/// The attachment rmw_zenoh sends with every message and expects on every message it takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Attachment {
    /// Per publisher, starting at 1.
    pub sequence_number: i64,
    /// System time at publication, nanoseconds since the Unix epoch.
    pub source_timestamp: i64,
    pub source_gid: [u8; GID_LEN],
}

/// The wire size of an [`Attachment`]: 8 + 8 + 1 (length byte) + 16.
pub const ATTACHMENT_LEN: usize = 33;

impl Attachment {
    /// zenoh-ext's serialisation, as zenoh-cpp's `ze_serializer` applies it to
    /// `(int64_t, int64_t, std::array<uint8_t, 16>)`: two little-endian i64, then the array as a
    /// sequence, i.e. its length as a LEB128 varint (16 is the single byte 0x10), then the bytes.
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[0..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp.to_le_bytes());
        out[16] = GID_LEN as u8;
        out[17..].copy_from_slice(&self.source_gid);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, String> {
        if bytes.len() != ATTACHMENT_LEN {
            return Err(format!(
                "attachment of {} bytes, expected {ATTACHMENT_LEN}",
                bytes.len()
            ));
        }
        if bytes[16] as usize != GID_LEN {
            return Err(format!(
                "attachment GID length byte {:#04x}, expected {GID_LEN:#04x}",
                bytes[16]
            ));
        }
        let i64_at = |at: usize| i64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
        Ok(Self {
            sequence_number: i64_at(0),
            source_timestamp: i64_at(8),
            source_gid: bytes[17..].try_into().expect("16 bytes"),
        })
    }
}

/// Nanoseconds since the Unix epoch (rmw_zenoh's `get_system_time_in_ns`).
pub fn system_time_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}
