//! Byte-for-byte wire checks against rmw_zenoh's conventions and ROS 2's CDR and type hashes.
//! The expected values come from rmw_zenoh's source (see src/rmw.rs), liveliness keys a ROS 2
//! demo talker on rmw_zenoh declared (quoted in a public project's source), and the RIHS01
//! constants `rosidl_generator_c` writes into generated `*__description.c` files.

use memseg_ros::cdr::CdrError;
use memseg_ros::msg::{CompressedImage, Float32, Header, Image, Message, Time};
use memseg_ros::rihs;
use memseg_ros::rmw::{self, Attachment, EntityKind, NodeId, Qos, TopicInfo};

fn small_image() -> Image {
    Image {
        header: Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "camera".into(),
        },
        height: 2,
        width: 3,
        encoding: "mono8".into(),
        is_bigendian: 0,
        step: 3,
        data: vec![10, 11, 12, 13, 14, 15],
    }
}

#[rustfmt::skip]
const SMALL_IMAGE_CDR: [u8; 58] = [
    0x00, 0x01, 0x00, 0x00,             // encapsulation: CDR little-endian, no options
    // payload offsets below count from here
    0x01, 0x00, 0x00, 0x00,             //  0: header.stamp.sec = 1 (int32)
    0x02, 0x00, 0x00, 0x00,             //  4: header.stamp.nanosec = 2 (uint32)
    0x07, 0x00, 0x00, 0x00,             //  8: header.frame_id length = 7 ("camera" + NUL)
    b'c', b'a', b'm', b'e', b'r', b'a', 0x00, // 12..19: "camera\0"
    0x00,                               // 19: padding to 4
    0x02, 0x00, 0x00, 0x00,             // 20: height = 2
    0x03, 0x00, 0x00, 0x00,             // 24: width = 3
    0x06, 0x00, 0x00, 0x00,             // 28: encoding length = 6 ("mono8" + NUL)
    b'm', b'o', b'n', b'o', b'8', 0x00, // 32..38: "mono8\0"
    0x00,                               // 38: is_bigendian = 0 (uint8, no alignment)
    0x00,                               // 39: padding to 4
    0x03, 0x00, 0x00, 0x00,             // 40: step = 3
    0x06, 0x00, 0x00, 0x00,             // 44: data length = 6 (sequence<uint8>)
    10, 11, 12, 13, 14, 15,             // 48..54: data
];

#[test]
fn image_cdr_matches_the_hand_computed_bytes() {
    assert_eq!(small_image().encode(), SMALL_IMAGE_CDR);
    assert_eq!(Image::decode(&SMALL_IMAGE_CDR).unwrap(), small_image());
}

#[test]
fn compressed_image_and_float32_cdr() {
    let c = CompressedImage {
        header: Header {
            stamp: Time { sec: -1, nanosec: 7 },
            frame_id: String::new(),
        },
        format: "png".into(),
        data: vec![0x89, 0x50],
    };
    #[rustfmt::skip]
    let expected = [
        0x00, 0x01, 0x00, 0x00,  // encapsulation
        0xff, 0xff, 0xff, 0xff,  //  0: sec = -1
        0x07, 0x00, 0x00, 0x00,  //  4: nanosec = 7
        0x01, 0x00, 0x00, 0x00,  //  8: frame_id length 1 (just the NUL)
        0x00,                    // 12: ""
        0x00, 0x00, 0x00,        // 13: padding to 16
        0x04, 0x00, 0x00, 0x00,  // 16: format length 4
        b'p', b'n', b'g', 0x00,  // 20: "png\0"
        0x02, 0x00, 0x00, 0x00,  // 24: data length 2
        0x89, 0x50,              // 28: data
    ];
    assert_eq!(c.encode(), expected);
    assert_eq!(CompressedImage::decode(&expected).unwrap(), c);
    let f = Float32 { data: 1.5 };
    assert_eq!(f.encode(), [0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0xc0, 0x3f]);
    assert_eq!(Float32::decode(&f.encode()).unwrap(), f);
}

#[test]
fn decode_of_encode_is_identity_for_a_camera_sized_frame() {
    let img = Image {
        header: Header {
            stamp: Time {
                sec: 1_700_000_000,
                nanosec: 999_999_999,
            },
            frame_id: "front_camera_optical_frame".into(),
        },
        height: 550,
        width: 688,
        encoding: "bgr8".into(),
        is_bigendian: 0,
        step: 688 * 3,
        data: (0..688 * 550 * 3).map(|i| (i * 31 % 251) as u8).collect(),
    };
    let bytes = img.encode();
    // 4 header + 8 stamp + 4 + 27 frame_id + 1 pad + 8 size + 4 + 5 encoding + 1 + 2 pad + 4 step
    // + 4 length + pixels
    assert_eq!(bytes.len(), 72 + 688 * 550 * 3);
    assert_eq!(Image::decode(&bytes).unwrap(), img);
}

#[test]
fn truncated_or_corrupt_buffers_are_errors_not_panics() {
    let good = SMALL_IMAGE_CDR;
    for cut in 0..good.len() {
        assert!(Image::decode(&good[..cut]).is_err(), "a buffer cut at {cut} decoded");
    }
    let mut huge = good;
    huge[48..52].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(Image::decode(&huge), Err(CdrError::Truncated { .. })));
    let mut unterminated = good;
    unterminated[22] = b'!'; // frame_id's NUL (the string starts at buffer offset 16)
    assert_eq!(Image::decode(&unterminated), Err(CdrError::StringNotTerminated(16)));
    let mut big_endian = good;
    big_endian[1] = 0x00;
    assert_eq!(Image::decode(&big_endian), Err(CdrError::Encapsulation([0, 0])));
    let mut longer = good.to_vec();
    longer.extend_from_slice(&[0; 8]);
    assert_eq!(Image::decode(&longer), Err(CdrError::Trailing(8)));
    // Every single-byte corruption either decodes to something or is an error.
    for at in 0..good.len() {
        let mut b = good;
        b[at] ^= 0xa5;
        let _ = Image::decode(&b);
    }
}

fn computed_hash<M: Message>() -> String {
    let (top, refs) = M::description();
    rihs::type_hash(&top, &refs)
}

#[test]
fn type_hashes_are_reproduced_from_the_type_descriptions() {
    // The constants are the ones ROS 2 generates (Image's also appears in docs/reference-facts.md,
    // measured against hiroz-msgs); recomputing them checks the RIHS01 JSON and the field lists.
    assert_eq!(computed_hash::<Time>(), Time::TYPE_HASH);
    assert_eq!(computed_hash::<Header>(), Header::TYPE_HASH);
    assert_eq!(computed_hash::<Float32>(), Float32::TYPE_HASH);
    assert_eq!(computed_hash::<CompressedImage>(), CompressedImage::TYPE_HASH);
    assert_eq!(
        computed_hash::<Image>(),
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    );
    assert_eq!(Image::TYPE_HASH, computed_hash::<Image>());
}

#[test]
fn topic_key_expression() {
    assert_eq!(
        rmw::topic_key_expr(0, "/camera/image_raw", Image::DDS_TYPE_NAME, Image::TYPE_HASH),
        "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    );
    assert_eq!(
        rmw::topic_key_expr(42, "/memseg/labels/", "t", "h"),
        "42/memseg/labels/t/h"
    );
}

fn talker() -> NodeId {
    NodeId {
        domain: 0,
        zid: "ae35e834a80cb2398c738e251c05e716".into(),
        nid: 0,
        enclave: "/".into(),
        namespace: "/".into(),
        name: "talker".into(),
    }
}

#[test]
fn liveliness_keys_match_what_a_ros_talker_on_rmw_zenoh_declares() {
    let chatter = TopicInfo {
        name: "/chatter".into(),
        dds_type: "std_msgs::msg::dds_::String_".into(),
        type_hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18".into(),
        qos: Qos::reliable(7),
    };
    assert_eq!(
        rmw::liveliness_key(&talker(), 11, EntityKind::Publisher, Some(&chatter)),
        "@ros2_lv/0/ae35e834a80cb2398c738e251c05e716/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/\
         RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
    );
    let events = TopicInfo {
        name: "/parameter_events".into(),
        dds_type: "rcl_interfaces::msg::dds_::ParameterEvent_".into(),
        type_hash: "RIHS01_043e627780fcad87a22d225bc2a037361dba713fca6a6b9f4b869a5aa0393204".into(),
        qos: Qos::reliable(1000),
    };
    assert_eq!(
        rmw::liveliness_key(&talker(), 9, EntityKind::Subscription, Some(&events)),
        "@ros2_lv/0/ae35e834a80cb2398c738e251c05e716/0/9/MS/%/%/talker/%parameter_events/\
         rcl_interfaces::msg::dds_::ParameterEvent_/RIHS01_043e627780fcad87a22d225bc2a037361dba713fca6a6b9f4b869a5aa0393204/::,1000:,:,:,,"
    );
    // The node's own token ends at its name, and uses its id twice.
    let mut ns = talker();
    ns.namespace = "/robot/front".into();
    assert_eq!(
        rmw::liveliness_key(&ns, 0, EntityKind::Node, None),
        "@ros2_lv/0/ae35e834a80cb2398c738e251c05e716/0/0/NN/%/%robot%front/talker"
    );
}

#[test]
fn qos_strings_leave_rmw_zenoh_defaults_empty() {
    assert_eq!(Qos::SENSOR_DATA.to_key_expr(), "2::,5:,:,:,,");
    assert_eq!(Qos::reliable(42).to_key_expr(), "::,:,:,:,,");
    let latched = Qos {
        durability: rmw::Durability::TransientLocal,
        history: rmw::History::KeepAll,
        ..Qos::reliable(1)
    };
    assert_eq!(latched.to_key_expr(), ":1:2,:,:,:,,");
}

#[test]
fn attachment_bytes_for_a_known_sequence_timestamp_and_gid() {
    let a = Attachment {
        sequence_number: 1,
        source_timestamp: 0x0102_0304_0506_0708,
        source_gid: std::array::from_fn(|i| i as u8),
    };
    #[rustfmt::skip]
    let expected: [u8; 33] = [
        0x01, 0, 0, 0, 0, 0, 0, 0,                        // sequence_number, int64 LE
        0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01,   // source_timestamp, int64 LE
        0x10,                                             // std::array<uint8_t,16> as a sequence: LEB128 length 16
        0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, // source_gid
    ];
    assert_eq!(a.encode(), expected);
    assert_eq!(Attachment::decode(&expected).unwrap(), a);
    assert!(Attachment::decode(&expected[..32]).is_err());
    let mut wrong_len = expected;
    wrong_len[16] = 0x0f;
    assert!(Attachment::decode(&wrong_len).is_err());
}

#[test]
fn gid_is_xxh3_128_of_the_liveliness_key_low_half_first() {
    // XXH3-128 of the empty input is 0x99aa06d3014798d86001c324468d497f (xxHash's test vector):
    // low 64 bits 0x6001c324468d497f, high 0x99aa06d3014798d8, each written little-endian.
    assert_eq!(
        rmw::gid(""),
        [
            0x7f, 0x49, 0x8d, 0x46, 0x24, 0xc3, 0x01, 0x60, 0xd8, 0x98, 0x47, 0x01, 0xd3, 0x06, 0xaa, 0x99
        ]
    );
    assert_ne!(rmw::gid("@ros2_lv/0/a/0/1/MP"), rmw::gid("@ros2_lv/0/a/0/2/MP"));
}
