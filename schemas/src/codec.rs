//! The only encode and decode functions of the key space. JSON messages carry
//! their schema name (`Message::SCHEMA`) in the Zenoh encoding; images are a
//! little-endian u32 header length, the JSON `ImageHeader`, then RGB8 rows.

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::check::{Check, MAX_IMAGE_SIDE};
use crate::messages::*;

/// A JSON message type and the schema name it is tagged with; `decode`
/// runs its `Check`.
pub trait Message: Serialize + DeserializeOwned + Check {
    const SCHEMA: &'static str;
}

macro_rules! messages {
    ($($t:ident),* $(,)?) => {
        $(impl Message for $t { const SCHEMA: &'static str = concat!("vservo.", stringify!($t)); })*
        /// The schema names of every JSON message.
        pub const MESSAGES: &[&str] = &[$(<$t as Message>::SCHEMA),*];

        /// Decodes `bytes` as the message named `schema`, checked, and drops
        /// it: whether the payload is one. None for a name not of this list.
        pub fn validate(schema: &str, bytes: &[u8]) -> Option<Result<(), DecodeError>> {
            $(if schema == <$t as Message>::SCHEMA {
                return Some(decode::<$t>(bytes).map(drop));
            })*
            None
        }

        /// Every JSON message's schema, by schema name.
        pub fn message_schemas() -> Vec<(&'static str, serde_json::Value)> {
            vec![$((
                <$t as Message>::SCHEMA,
                serde_json::to_value(schemars::schema_for!($t)).expect("schema serialises"),
            ),)*]
        }
    };
}

messages!(
    TaskSpec,
    Recorded,
    Ready,
    Start,
    ImageHeader,
    KinematicPose,
    GroundTruth,
    LedMeasurement,
    InitResult,
    ObjectObservation,
    Estimate,
    ControlScrew,
    HeadCommand,
    CaptureRequest,
    Status,
    TaskResult,
    Fault,
);

/// The schema name of binary images.
pub const IMAGE_SCHEMA: &str = "vservo.Image";

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("not a {schema} message: {reason}")]
    Json {
        schema: &'static str,
        reason: String,
    },
    #[error("not an image message: {0}")]
    Image(String),
    #[error("not a {ty} message: {reason}")]
    Cdr { ty: &'static str, reason: String },
}

pub fn encode<T: Message>(msg: &T) -> Vec<u8> {
    serde_json::to_vec(msg).expect("messages serialise")
}

/// Decodes a JSON message and checks it; the error names the field that failed.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<T, DecodeError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    let msg: T = serde_path_to_error::deserialize(de).map_err(|e| DecodeError::Json {
        schema: T::SCHEMA,
        reason: e.to_string(),
    })?;
    msg.check().map_err(|e| DecodeError::Json {
        schema: T::SCHEMA,
        reason: e.to_string(),
    })?;
    Ok(msg)
}

/// Writes an image message into `out` (cleared first, its capacity reused).
pub fn encode_image(header: &ImageHeader, rgb: &[u8], out: &mut Vec<u8>) {
    out.clear();
    let json = serde_json::to_vec(header).expect("headers serialise");
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(rgb);
}

/// Splits an image message into its header and RGB8 pixels, checking sizes.
pub fn decode_image(bytes: &[u8]) -> Result<(ImageHeader, &[u8]), DecodeError> {
    let bad = |s: &str| DecodeError::Image(s.to_string());
    let (len, rest) =
        split_length(bytes).ok_or_else(|| bad("shorter than its 4-byte header length"))?;
    let json = rest.get(..len).ok_or_else(|| bad("truncated header"))?;
    let rgb = &rest[len..];
    let header: ImageHeader =
        serde_json::from_slice(json).map_err(|e| bad(&format!("header: {e}")))?;
    header.check().map_err(|e| bad(&format!("header: {e}")))?;
    let want = header.width as usize * header.height as usize * 3;
    if rgb.len() != want {
        return Err(DecodeError::Image(format!(
            "{}x{} RGB needs {want} bytes, got {}",
            header.width,
            header.height,
            rgb.len()
        )));
    }
    Ok((header, rgb))
}

// The header's check bounds both sides, so the size product cannot overflow.
const _: () = assert!((MAX_IMAGE_SIDE as u64) * (MAX_IMAGE_SIDE as u64) * 3 < usize::MAX as u64);

/// A little-endian u32 length and what follows it.
fn split_length(bytes: &[u8]) -> Option<(usize, &[u8])> {
    let (len, rest) = bytes.split_first_chunk::<4>()?;
    Some((u32::from_le_bytes(*len) as usize, rest))
}

/// A stereo pair of image messages in one payload (the capture reply).
pub fn encode_pair(left: &[u8], right: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + left.len() + right.len());
    out.extend_from_slice(&(left.len() as u32).to_le_bytes());
    out.extend_from_slice(left);
    out.extend_from_slice(right);
    out
}

pub fn decode_pair(bytes: &[u8]) -> Result<[(ImageHeader, &[u8]); 2], DecodeError> {
    let truncated = || DecodeError::Image("truncated pair".into());
    let (len, rest) = split_length(bytes).ok_or_else(truncated)?;
    let left = rest.get(..len).ok_or_else(truncated)?;
    Ok([decode_image(left)?, decode_image(&rest[len..])?])
}
