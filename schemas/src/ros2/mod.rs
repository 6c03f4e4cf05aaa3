//! ROS 2's view of vservo: the message types it speaks (their `.msg` text,
//! RIHS01 type hash and CDR form) and rmw_zenoh's key expressions, so that
//! `ros2 topic`, rosbag2 and Foxglove read vservo without a bridge of theirs.

pub mod msg;
pub mod rmw;
pub mod robot;

use serde::Serialize;
use serde::de::DeserializeOwned;
use sha2::{Digest, Sha256};

use crate::codec::DecodeError;

/// A ROS 2 message type.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// Its full name, `sensor_msgs/msg/Image`.
    const TYPE: &'static str;
}

/// CDR's encapsulation header for little-endian plain CDR.
const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// A message as ROS 2 puts it on the wire and rosbag2 in a bag: the
/// encapsulation header, then little-endian CDR (aligned from after it).
pub fn encode<T: RosMessage>(msg: &T, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&CDR_LE);
    cdr_encoding::to_writer::<_, byteorder::LittleEndian, _>(&mut *out, msg)
        .expect("vservo's ROS 2 messages have known lengths");
}

/// Reads a message in either byte order; the error says what was wrong.
pub fn decode<T: RosMessage>(bytes: &[u8]) -> Result<T, DecodeError> {
    let fail = |reason: String| DecodeError::Cdr {
        ty: T::TYPE,
        reason,
    };
    let (header, body) = bytes.split_first_chunk::<4>().ok_or_else(|| {
        fail(format!(
            "{} bytes, shorter than the CDR header",
            bytes.len()
        ))
    })?;
    let read = match *header {
        CDR_LE => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        CDR_BE => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        h => return Err(fail(format!("encapsulation {h:02x?} is not plain CDR"))),
    };
    read.map(|(m, _)| m).map_err(|e| fail(e.to_string()))
}

/// rmw's name of a type in DDS form: `sensor_msgs::msg::dds_::Image_`.
pub fn dds_type(ty: &str) -> String {
    match ty.rsplit_once('/') {
        Some((package, name)) => format!("{}::dds_::{name}_", package.replace('/', "::")),
        None => ty.to_string(),
    }
}

/// One field of a `.msg` definition.
struct Field<'a> {
    name: &'a str,
    /// `uint8`, `string` or a message type `std_msgs/Header`.
    base: &'a str,
    array: Array,
}

#[derive(Clone, Copy)]
enum Array {
    None,
    Fixed(u64),
    Bounded(u64),
    Unbounded,
}

/// The fields of a definition; constants and comments are not fields.
fn fields(definition: &str) -> impl Iterator<Item = Field<'_>> {
    definition.lines().filter_map(|line| {
        let line = line.split('#').next()?.trim();
        let mut words = line.split_whitespace();
        let (ty, name) = (words.next()?, words.next()?);
        if name.contains('=') || words.next() == Some("=") {
            return None;
        }
        let (base, array) = match ty.split_once('[') {
            None => (ty, Array::None),
            Some((base, rest)) => {
                let n = rest.trim_end_matches(']');
                let array = if n.is_empty() {
                    Array::Unbounded
                } else if let Some(n) = n.strip_prefix("<=") {
                    Array::Bounded(n.parse().ok()?)
                } else {
                    Array::Fixed(n.parse().ok()?)
                };
                (base, array)
            }
        };
        Some(Field { name, base, array })
    })
}

/// `std_msgs/Header` or `std_msgs/msg/Header` as `std_msgs/msg/Header`;
/// None for a primitive type.
fn full_name(base: &str) -> Option<String> {
    let (package, name) = base.split_once('/')?;
    Some(match name.split_once('/') {
        Some(_) => base.to_string(),
        None => format!("{package}/msg/{name}"),
    })
}

/// The message types `ty` refers to, each once, depth first.
fn dependencies(ty: &str) -> Vec<String> {
    fn walk(ty: &str, seen: &mut Vec<String>) {
        for f in fields(msg::definition(ty).unwrap_or("")) {
            if let Some(name) = full_name(f.base)
                && !seen.contains(&name)
            {
                seen.push(name.clone());
                walk(&name, seen);
            }
        }
    }
    let mut seen = Vec::new();
    walk(ty, &mut seen);
    seen
}

/// The schema rosbag2's MCAP storage writes for a type (`ros2msg`): its
/// definition, then each type it refers to under a `MSG:` line.
pub fn schema_text(ty: &str) -> String {
    let mut text = msg::definition(ty).unwrap_or("").to_string();
    for dep in dependencies(ty) {
        text.push_str(&"=".repeat(80));
        text.push_str("\nMSG: ");
        text.push_str(&dep.replace("/msg/", "/"));
        text.push('\n');
        text.push_str(msg::definition(&dep).unwrap_or(""));
    }
    text
}

/// REP 2011's type hash, `RIHS01_<sha256>`: the SHA-256 of the type's
/// description (its fields and those of every type it refers to, sorted by
/// name, without default values) as Python's `json.dumps` writes it.
pub fn type_hash(ty: &str) -> String {
    let describe = |ty: &str| {
        let mut s = format!("{{\"type_name\": \"{ty}\", \"fields\": [");
        for (i, f) in fields(msg::definition(ty).unwrap_or("")).enumerate() {
            let nested = full_name(f.base);
            let (mut id, string_capacity) = match nested {
                Some(_) => (1, 0),
                None => primitive_id(f.base),
            };
            let capacity = match f.array {
                Array::None => 0,
                Array::Fixed(n) => {
                    id += 48;
                    n
                }
                Array::Bounded(n) => {
                    id += 96;
                    n
                }
                Array::Unbounded => {
                    id += 144;
                    0
                }
            };
            if i > 0 {
                s.push_str(", ");
            }
            s.push_str(&format!(
                "{{\"name\": \"{}\", \"type\": {{\"type_id\": {id}, \"capacity\": {capacity}, \
                 \"string_capacity\": {string_capacity}, \"nested_type_name\": \"{}\"}}}}",
                f.name,
                nested.unwrap_or_default()
            ));
        }
        s.push_str("]}");
        s
    };
    let mut referenced = dependencies(ty);
    referenced.sort();
    let referenced: Vec<String> = referenced.iter().map(|t| describe(t)).collect();
    let text = format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        describe(ty),
        referenced.join(", ")
    );
    let digest = Sha256::digest(text.as_bytes());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    format!("RIHS01_{hex}")
}

/// type_description_interfaces/FieldType's id of a primitive type, and its
/// string capacity (`string<=N`).
fn primitive_id(base: &str) -> (u8, u64) {
    if let Some(n) = base.strip_prefix("string<=") {
        return (21, n.parse().unwrap_or(0));
    }
    let id = match base {
        "int8" => 2,
        "uint8" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "char" => 13,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        _ => 0,
    };
    (id, 0)
}

#[cfg(test)]
mod tests {
    use super::msg::*;
    use super::*;

    #[test]
    fn a_message_reads_back_as_written_in_either_byte_order() {
        let image = Image {
            header: Header::at(1.25, "L"),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: Bytes((0..18).collect()),
        };
        let mut bytes = Vec::new();
        encode(&image, &mut bytes);
        assert_eq!(bytes[..4], CDR_LE);
        // Header: sec 1, nanosec 250000000, "L\0" (length 2), then the fields.
        assert_eq!(bytes[4..8], 1i32.to_le_bytes());
        assert_eq!(bytes[8..12], 250_000_000u32.to_le_bytes());
        assert_eq!(bytes[12..16], 2u32.to_le_bytes());
        assert_eq!(decode::<Image>(&bytes).unwrap(), image);
        let big = cdr_encoding::to_vec::<_, byteorder::BigEndian>(&image).unwrap();
        let big = [&CDR_BE[..], &big].concat();
        assert_eq!(decode::<Image>(&big).unwrap(), image);
    }

    #[test]
    fn garbage_is_refused_naming_the_type() {
        for bytes in [
            &b""[..],
            &[0, 1, 0, 0, 7][..],
            &[9, 9, 0, 0, 0, 0, 0, 0][..],
        ] {
            let e = decode::<TwistStamped>(bytes).unwrap_err().to_string();
            assert!(e.contains("geometry_msgs/msg/TwistStamped"), "{e}");
        }
        // A sequence that claims more elements than there are bytes.
        let mut bytes = CDR_LE.to_vec();
        bytes.extend_from_slice(&[0; 8]);
        bytes.extend_from_slice(&1u32.to_le_bytes());
        bytes.push(0);
        bytes.extend_from_slice(&[0; 3]);
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode::<JointState>(&bytes).is_err());
    }

    #[test]
    fn schemas_carry_every_type_they_refer_to_once() {
        let text = schema_text(TfMessage::TYPE);
        assert!(text.starts_with("geometry_msgs/TransformStamped[] transforms\n"));
        for dep in [
            "geometry_msgs/TransformStamped",
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ] {
            assert_eq!(text.matches(&format!("MSG: {dep}\n")).count(), 1, "{dep}");
        }
        assert_eq!(dds_type(Image::TYPE), "sensor_msgs::msg::dds_::Image_");
        for ty in ALL {
            assert!(msg::definition(ty).is_some(), "{ty}");
            for dep in dependencies(ty) {
                assert!(msg::definition(&dep).is_some(), "{ty} needs {dep}");
            }
            let hash = type_hash(ty);
            assert_eq!(hash.len(), 7 + 64, "{hash}");
        }
    }
}
