//! The recorder (contract, "Recording"): one MCAP file per task with every
//! message of the task, a channel per Zenoh key carrying its schema
//! (jsonschema for JSON messages), log time = receive time, publish time =
//! sim time, per-channel sequence numbers, zstd chunks, summary and index,
//! and a metadata record with the task. Derived channels make the file
//! Foxglove-ready: `/tf` (FrameTransforms), `/scene` (SceneUpdate), and per camera `/camera/<side>/image`
//! (RawImage), `/status` (the task's status, for plots), `/camera/<side>/leds` (ImageAnnotations of the detected LEDs)
//! and `/camera/<side>/calibration` (CameraCalibration of the true camera).
//! The same layout serves a live view over Foxglove's WebSocket (`live`).
//! `ros2` lays the same samples out as ROS 2 topics, for a bag (`bag`) or
//! rmw_zenoh's keys (`ros2_live`).

mod bag;
mod layout;
pub mod live;
mod read;
mod recording;
pub mod ros2;
pub mod ros2_live;
mod service;
mod sink;

pub use bag::*;
pub use layout::*;
pub use read::*;
pub use recording::*;
pub use service::*;
pub use sink::*;

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Record;

#[cfg(test)]
mod tests {
    use super::*;

    use std::path::{Path, PathBuf};

    use vservo_schemas::messages::TaskSpec;

    fn spec(recording: Option<&str>) -> TaskSpec {
        TaskSpec {
            id: "t1".into(),
            controller: vservo_schemas::messages::Controller::Hybrid,
            scenario: vservo_schemas::Preset::Table1.scenario(),
            seed: 1,
            clock: vservo_schemas::messages::Clock::Lockstep,
            services: vec![NAME],
            recording: recording.map(String::from),
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        }
    }

    #[test]
    fn a_spec_never_names_a_file_outside_the_folder() {
        let dir = Path::new("/srv/recordings");
        let default = dir.join("t1.mcap");
        for hostile in [
            "/tmp/evil/x.mcap",
            "/srv/recordings/../x.mcap",
            "/srv/recordings/./../../etc/x.mcap",
            "/srv/recordings-other/x.mcap",
            "/srv/recordings/x.sh",
            "x.mcap",
            "",
        ] {
            assert_eq!(path_of(&spec(Some(hostile)), dir), default, "{hostile}");
        }
        assert_eq!(path_of(&spec(None), dir), default);
        assert_eq!(
            path_of(&spec(Some("/srv/recordings/s1-hybrid.attempt0.mcap")), dir),
            dir.join("s1-hybrid.attempt0.mcap")
        );
        let here = std::env::current_dir().unwrap();
        assert_eq!(
            path_of(&spec(Some("recordings/a.mcap")), Path::new("recordings")),
            Path::new("recordings").join("a.mcap"),
            "relative paths are read from {}",
            here.display()
        );
    }

    fn recorded(dir: &Path, status_frames: u64) -> PathBuf {
        use vservo_schemas::codec::{Message, encode};
        let spec = spec(None);
        let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
        let path = dir.join("t1.mcap");
        let mut rec = Recording::create(&path, &spec).unwrap();
        rec.write(&Sample {
            key: keys.task().into(),
            schema: Some(TaskSpec::SCHEMA.into()),
            payload: encode(&spec).into(),
            log_time: 1,
        })
        .unwrap();
        // Incompressible payloads, so that the file spans several chunks.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for frame in 0..status_frames {
            let noise: Vec<u8> = (0..64 * 1024)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect();
            rec.write(&Sample {
                key: format!("vservo/t1/noise/{}", frame % 3),
                schema: None,
                payload: noise.into(),
                log_time: 2 + frame,
            })
            .unwrap();
        }
        rec.finish().unwrap();
        path
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("vservo-reader-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_recording_streams_back_whole_and_a_cut_one_gives_its_complete_part() {
        let dir = scratch("cut");
        let path = recorded(&dir, 200);
        let mut whole = open(&path).unwrap();
        assert_eq!(whole.spec.id, "t1");
        let n = whole.by_ref().count();
        assert_eq!(n, 201);
        assert_eq!(whole.truncated(), None);

        let bytes = std::fs::read(&path).unwrap();
        assert!(
            bytes.len() > 3 * CHUNK_BYTES as usize,
            "{} bytes",
            bytes.len()
        );
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let mut part = open(&cut).unwrap();
        let m = part.by_ref().count();
        assert!((1..n).contains(&m), "{m} of {n} messages");
        assert!(part.truncated().unwrap().contains("ends early"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_recording_whose_task_id_is_a_path_holds_no_task() {
        use vservo_schemas::codec::{Message, encode};
        let dir = scratch("hostile-id");
        let path = dir.join("x.mcap");
        let mut hostile = spec(None);
        hostile.id = "../../etc/evil".into();
        let mut rec = Recording::create(&path, &spec(None)).unwrap();
        rec.write(&Sample {
            key: "vservo/t1/task".into(),
            schema: Some(TaskSpec::SCHEMA.into()),
            payload: encode(&hostile).into(),
            log_time: 1,
        })
        .unwrap();
        rec.finish().unwrap();
        // Analyze and replay name their files by the id: none is taken.
        let e = format!("{:#}", open(&path).err().expect("refused"));
        assert!(e.contains("holds no vservo task"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_crafted_length_is_refused_in_one_line_without_allocating_it() {
        let dir = scratch("crafted");
        // A record (then a chunk) that claims a terabyte, in under 100 bytes.
        for opcode in [0x01u8, 0x06] {
            let mut bytes = mcap::MAGIC.to_vec();
            bytes.push(opcode);
            bytes.extend_from_slice(&(1u64 << 40).to_le_bytes());
            bytes.extend_from_slice(&[0u8; 64]);
            assert!(bytes.len() < 100);
            let path = dir.join(format!("crafted-{opcode}.mcap"));
            std::fs::write(&path, &bytes).unwrap();
            let e = format!("{:#}", open(&path).err().expect("refused"));
            assert!(e.contains("holds no vservo task"), "{e}");
            assert_eq!(e.lines().count(), 1, "{e}");
        }
        let path = dir.join("not.mcap");
        std::fs::write(&path, b"hello").unwrap();
        let e = format!("{:#}", open(&path).err().expect("refused"));
        assert!(e.contains("not an MCAP file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
