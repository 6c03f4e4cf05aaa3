//! rmw_zenoh's conventions (its `docs/design.md`): a topic's data key
//! `<domain>/<topic>/<dds type>/<type hash>`, the graph's liveliness tokens
//! under `@ros2_lv`, and the attachment each sample carries.

use super::{dds_type, type_hash};

/// rmw_zenoh's admin space for graph tokens.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// The QoS of vservo's publishers as rmw_zenoh writes it in a token
/// (values equal to rmw's default left empty): reliable, volatile, keep all,
/// as the bridge blocks rather than drop a sample to a slow reader.
pub const QOS: &str = "::2,:,:,:,,";

/// A name as one ROS 2 name token (letters, digits and `_`, not starting
/// with a digit), one to one: `_` becomes `__`, any other character and a
/// leading digit `_` and its hex code (`t-01` is `t_2d01`, `1x` is `_31x`),
/// so two task ids never share a topic.
pub fn name_token(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    for (i, c) in s.chars().enumerate() {
        match c {
            '_' => out.push_str("__"),
            c if c.is_ascii_alphabetic() || (c.is_ascii_digit() && i > 0) => out.push(c),
            c => {
                let mut utf8 = [0u8; 4];
                for b in c.encode_utf8(&mut utf8).bytes() {
                    out.push_str(&format!("_{b:02x}"));
                }
            }
        }
    }
    out
}

/// Slashes as `%`, as tokens carry names and namespaces in one chunk.
fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The key a topic's samples go on.
pub fn data_key(domain: u32, topic: &str, ty: &str) -> String {
    format!(
        "{domain}/{}/{}/{}",
        topic.trim_matches('/'),
        dds_type(ty),
        type_hash(ty)
    )
}

/// Where a node lives in the graph.
#[derive(Debug, Clone)]
pub struct Node {
    pub domain: u32,
    /// The Zenoh session's id, as Zenoh prints it.
    pub zid: String,
    pub id: u64,
    /// `/vservo`, or empty.
    pub namespace: String,
    pub name: String,
}

impl Node {
    fn prefix(&self, entity: u64, kind: &str) -> String {
        let namespace = if self.namespace.is_empty() {
            "%".to_string()
        } else {
            mangle(&self.namespace)
        };
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{entity}/{kind}/%/{namespace}/{}",
            self.domain, self.zid, self.id, self.name
        )
    }

    /// The node's token (`NN`).
    pub fn token(&self) -> String {
        self.prefix(self.id, "NN")
    }

    /// A publisher's token (`MP`): its topic, type, hash and QoS.
    pub fn publisher_token(&self, entity: u64, topic: &str, ty: &str) -> String {
        self.endpoint_token(entity, "MP", topic, ty)
    }

    /// A subscription's token (`MS`), in the publisher's form.
    pub fn subscriber_token(&self, entity: u64, topic: &str, ty: &str) -> String {
        self.endpoint_token(entity, "MS", topic, ty)
    }

    fn endpoint_token(&self, entity: u64, kind: &str, topic: &str, ty: &str) -> String {
        format!(
            "{}/{}/{}/{}/{QOS}",
            self.prefix(entity, kind),
            mangle(topic),
            dds_type(ty),
            type_hash(ty)
        )
    }
}

/// A sample's attachment as rmw_zenoh writes it with Zenoh's serializer:
/// the keys and values `sequence_number` (i64), `source_timestamp` (i64,
/// ns) and `source_gid` (16 bytes), each string and byte block behind its
/// LEB128 length.
pub fn attachment(sequence: i64, timestamp_ns: i64, gid: &[u8; 16], out: &mut Vec<u8>) {
    fn block(out: &mut Vec<u8>, bytes: &[u8]) {
        let mut n = bytes.len();
        loop {
            let byte = (n & 0x7f) as u8;
            n >>= 7;
            if n == 0 {
                out.push(byte);
                break;
            }
            out.push(byte | 0x80);
        }
        out.extend_from_slice(bytes);
    }
    out.clear();
    block(out, b"sequence_number");
    out.extend_from_slice(&sequence.to_le_bytes());
    block(out, b"source_timestamp");
    out.extend_from_slice(&timestamp_ns.to_le_bytes());
    block(out, b"source_gid");
    block(out, gid);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_tokens_follow_rmw_zenoh() {
        let key = data_key(7, "/vservo/t1/screw", "geometry_msgs/msg/TwistStamped");
        let (head, hash) = key.rsplit_once('/').unwrap();
        assert_eq!(
            head,
            "7/vservo/t1/screw/geometry_msgs::msg::dds_::TwistStamped_"
        );
        assert!(hash.starts_with("RIHS01_"));
        let node = Node {
            domain: 7,
            zid: "ab12".into(),
            id: 0,
            namespace: "/vservo".into(),
            name: "bridge".into(),
        };
        assert_eq!(node.token(), "@ros2_lv/7/ab12/0/0/NN/%/%vservo/bridge");
        let token = node.publisher_token(3, "/vservo/t1/screw", "geometry_msgs/msg/TwistStamped");
        assert!(token.starts_with(
            "@ros2_lv/7/ab12/0/3/MP/%/%vservo/bridge/%vservo%t1%screw/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_"
        ));
        assert!(token.ends_with("/::2,:,:,:,,"));
        let sub = node.subscriber_token(4, "/robot/cmd_twist", "geometry_msgs/msg/TwistStamped");
        assert!(
            sub.starts_with("@ros2_lv/7/ab12/0/4/MS/%/%vservo/bridge/%robot%cmd_twist/"),
            "{sub}"
        );
        assert_eq!(name_token("t-01"), "t_2d01");
        assert_eq!(name_token("9x"), "_39x");
        assert_eq!(name_token("t18f25a"), "t18f25a");
        // One to one over task ids, which could otherwise share topics.
        let ids = [
            "t-01", "t_01", "t__01", "t_2d01", "1", "t1", "_31", "a-", "a_",
        ];
        let tokens: std::collections::HashSet<String> = ids.iter().map(|i| name_token(i)).collect();
        assert_eq!(tokens.len(), ids.len(), "{tokens:?}");
        for t in &tokens {
            assert!(
                t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
                "{t}"
            );
            assert!(!t.starts_with(|c: char| c.is_ascii_digit()), "{t}");
        }
    }

    #[test]
    fn the_attachment_holds_its_three_values() {
        let mut out = Vec::new();
        attachment(5, -2, &[9; 16], &mut out);
        assert_eq!(out[0] as usize, "sequence_number".len());
        assert_eq!(out[16..24], 5i64.to_le_bytes());
        assert_eq!(out[24] as usize, "source_timestamp".len());
        assert_eq!(out[41..49], (-2i64).to_le_bytes());
        assert_eq!(out[49] as usize, "source_gid".len());
        assert_eq!(out[60], 16);
        assert_eq!(out[61..], [9; 16]);
    }
}
