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

    /// A sink that keeps what was logged, by topic.
    #[derive(Default)]
    struct Kept {
        topics: Vec<String>,
        logged: Vec<(String, Vec<u8>)>,
        closed: Vec<String>,
    }

    impl Sink for Kept {
        fn channel(
            &mut self,
            topic: &str,
            _schema: Option<SchemaDef>,
            _encoding: &str,
            _metadata: &std::collections::BTreeMap<String, String>,
        ) -> anyhow::Result<u32> {
            self.topics.push(topic.to_string());
            Ok(self.topics.len() as u32 - 1)
        }

        fn log(
            &mut self,
            channel: u32,
            _: u32,
            payload: &[u8],
            _: u64,
            _: u64,
        ) -> anyhow::Result<()> {
            let topic = self.topics[channel as usize].clone();
            self.logged.push((topic, payload.to_vec()));
            Ok(())
        }

        fn close(&mut self, channel: u32) {
            self.closed.push(self.topics[channel as usize].clone());
        }
    }

    fn sample(key: &str, payload: Vec<u8>, log_time_s: u64) -> Sample {
        Sample {
            key: key.into(),
            schema: None,
            payload: payload.into(),
            log_time: log_time_s * 1_000_000_000,
        }
    }

    fn task_spec(id: &str) -> Vec<u8> {
        vservo_schemas::codec::encode(&TaskSpec {
            id: id.into(),
            ..spec(None)
        })
    }

    /// Keys no service owns open channels up to `MAX_CHANNELS` and no more:
    /// a peer cannot grow the table without end, and the known keys recorded
    /// before still take their samples.
    #[test]
    fn a_flood_of_unknown_keys_opens_a_bounded_number_of_channels() {
        let mut layout = Layout::live(Kept::default());
        layout
            .write(&sample("vservo/t1/status", b"{}".to_vec(), 1))
            .unwrap();
        for n in 0..layout::MAX_CHANNELS + 100 {
            layout
                .write(&sample(&format!("vservo/t1/junk/{n}"), b"x".to_vec(), 1))
                .unwrap();
        }
        assert_eq!(layout.sink.topics.len(), layout::MAX_CHANNELS);
        let logged = layout.sink.logged.len();
        layout
            .write(&sample("vservo/t1/status", b"{}".to_vec(), 2))
            .unwrap();
        assert!(
            layout.sink.logged.len() > logged,
            "the status is still recorded"
        );
    }

    #[test]
    fn a_live_view_shows_one_task_until_its_result_or_its_silence() {
        let mut layout = Layout::live(Kept::default());
        let status = |task: &str, t: u64| {
            sample(
                &format!("vservo/{task}/status"),
                task.as_bytes().to_vec(),
                t,
            )
        };
        layout
            .write(&sample("vservo/a/task", task_spec("a"), 0))
            .unwrap();
        layout
            .write(&sample("vservo/b/task", task_spec("b"), 0))
            .unwrap();
        for t in 1..4 {
            layout.write(&status("a", t)).unwrap();
            layout.write(&status("b", t)).unwrap();
        }
        let shown = |l: &Layout<Kept>| -> Vec<String> {
            l.sink
                .logged
                .iter()
                .filter(|(topic, _)| topic == STATUS_TOPIC)
                .map(|(_, p)| String::from_utf8(p.clone()).unwrap())
                .collect()
        };
        assert_eq!(shown(&layout), ["a", "a", "a"]);
        // a's result: b speaks next and takes the view.
        layout
            .write(&sample("vservo/a/result", b"{}".to_vec(), 4))
            .unwrap();
        layout.write(&status("b", 5)).unwrap();
        assert_eq!(shown(&layout), ["a", "a", "a", "b"]);
        // b falls silent (its supervisor gone): after 5 s, c takes over.
        layout
            .write(&sample("vservo/c/task", task_spec("c"), 6))
            .unwrap();
        layout.write(&status("c", 7)).unwrap();
        layout.write(&status("c", 11)).unwrap();
        assert_eq!(shown(&layout), ["a", "a", "a", "b", "c"]);
        // Every task's own keys are channels all along.
        assert!(layout.sink.topics.contains(&"vservo/b/status".to_string()));
    }

    #[test]
    fn the_ros2_view_closes_a_tasks_topics_at_its_result_and_lets_the_oldest_go() {
        use crate::ros2::{Names, Ros2Layout};
        let mut layout = Ros2Layout::new(Kept::default(), Names::PerTask);
        layout.grace = std::time::Duration::ZERO;
        let screw = vservo_schemas::codec::encode(&vservo_schemas::messages::ControlScrew {
            frame: 1,
            t: 0.04,
            e_screw: Default::default(),
            error_m: None,
            error_rad: None,
            converged: false,
            stale: false,
            searching: false,
        });
        // A recording may hold its task twice: one URDF all the same.
        layout.write("vservo/t-1/task", &task_spec("t-1")).unwrap();
        layout.write("vservo/t-1/task", &task_spec("t-1")).unwrap();
        layout.write("vservo/t-1/control/screw", &screw).unwrap();
        assert_eq!(layout.messages, 2);
        let first = ["/vservo/t_2d1/robot_description", "/vservo/t_2d1/screw"];
        assert_eq!(layout.sink.topics, first);
        layout.write("vservo/t-1/result", b"{}").unwrap();
        let mut closed = layout.sink.closed.clone();
        closed.sort();
        assert_eq!(closed, first);
        // A task never heard of publishes nothing.
        layout.write("vservo/ghost/control/screw", &screw).unwrap();
        assert_eq!(layout.sink.topics.len(), 2);
        // 65 tasks announced and speaking: the first gives way, its topics closed.
        for i in 0..65 {
            let id = format!("x{i}");
            layout
                .write(&format!("vservo/{id}/task"), &task_spec(&id))
                .unwrap();
            layout
                .write(&format!("vservo/{id}/control/screw"), &screw)
                .unwrap();
        }
        let closed = &layout.sink.closed[2..];
        assert!(
            closed.len() == 2 && closed.iter().all(|t| t.starts_with("/vservo/x0/")),
            "{closed:?}"
        );
    }

    #[test]
    fn a_sample_that_reaches_the_ros2_view_after_its_tasks_result_is_published() {
        use crate::ros2::{Names, Ros2Layout};
        let mut layout = Ros2Layout::new(Kept::default(), Names::PerTask);
        layout.grace = std::time::Duration::from_millis(50);
        let screw = |frame: u64| {
            vservo_schemas::codec::encode(&vservo_schemas::messages::ControlScrew {
                frame,
                t: frame as f64 * 0.04,
                e_screw: Default::default(),
                error_m: None,
                error_rad: None,
                converged: false,
                stale: false,
                searching: false,
            })
        };
        layout.write("vservo/a/task", &task_spec("a")).unwrap();
        layout.write("vservo/a/control/screw", &screw(1)).unwrap();
        layout.write("vservo/a/result", b"{}").unwrap();
        // The last screw, overtaken by the result on the way.
        layout.write("vservo/a/control/screw", &screw(2)).unwrap();
        assert_eq!(layout.messages, 3, "the URDF and both screws");
        assert!(layout.sink.closed.is_empty());
        std::thread::sleep(std::time::Duration::from_millis(60));
        layout.write("vservo/b/task", &task_spec("b")).unwrap();
        let mut closed = layout.sink.closed.clone();
        closed.sort();
        assert_eq!(closed, ["/vservo/a/robot_description", "/vservo/a/screw"]);
    }
}
