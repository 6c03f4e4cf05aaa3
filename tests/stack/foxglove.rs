//! `vservo up --foxglove`: a running task seen live over Foxglove's
//! WebSocket protocol, with a real client.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::common::{Up, post_task, wait_task};

#[test]
fn foxglove_sees_a_running_task_live_in_the_recordings_layout() {
    let _cores = crate::common::shared();
    let up = Up::local(&["--foxglove", "127.0.0.1:0"]);
    let url = up
        .log()
        .lines()
        .find_map(|l| l.strip_prefix("vservo up: Foxglove live view on "))
        .expect("the live view's address")
        .to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut request = url.as_str().into_client_request().unwrap();
        request
            .headers_mut()
            .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
        let (mut ws, _) = tokio_tungstenite::connect_async(request).await.unwrap();
        let id = post_task(&up, &json!({"clock": "realtime", "seed": 3}));
        // A second task at once: the derived channels follow one of them.
        let other = post_task(&up, &json!({"clock": "lockstep", "seed": 4}));
        let wanted = [
            "/status".to_string(),
            "/camera/left/image".to_string(),
            "/tf".to_string(),
            format!("vservo/{id}/fusion/estimate"),
        ];
        // topic -> (channel id, schema name)
        let mut channels: HashMap<String, (u64, String)> = HashMap::new();
        let mut subscribed = false;
        let mut statuses = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while statuses.len() < 5 {
            assert!(
                Instant::now() < deadline,
                "advertised {:?}, {} statuses",
                channels.keys(),
                statuses.len()
            );
            let msg = tokio::time::timeout(Duration::from_secs(10), ws.next())
                .await
                .expect("the server keeps talking")
                .unwrap()
                .unwrap();
            match msg {
                Message::Text(text) => {
                    let v: Value = serde_json::from_str(&text).unwrap();
                    if v["op"] == "advertise" {
                        for c in v["channels"].as_array().unwrap() {
                            let topic = c["topic"].as_str().unwrap().to_string();
                            let schema = c["schemaName"].as_str().unwrap_or("").to_string();
                            channels.insert(topic, (c["id"].as_u64().unwrap(), schema));
                        }
                    }
                }
                Message::Binary(data) => {
                    // messageData: opcode 1, subscription id, receive time, payload.
                    assert_eq!(data[0], 1);
                    assert_eq!(u32::from_le_bytes(data[1..5].try_into().unwrap()), 1);
                    let status: Value = serde_json::from_slice(&data[13..]).unwrap();
                    statuses.push(status);
                }
                _ => {}
            }
            if !subscribed && wanted.iter().all(|t| channels.contains_key(t)) {
                let (status, _) = &channels["/status"];
                let sub =
                    json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": status}]});
                ws.send(Message::Text(sub.to_string().into()))
                    .await
                    .unwrap();
                subscribed = true;
            }
        }
        // The same channels and schemas as a recording's.
        assert_eq!(channels["/camera/left/image"].1, "foxglove.RawImage");
        assert_eq!(channels["/tf"].1, "foxglove.FrameTransforms");
        assert_eq!(channels["/status"].1, "vservo.Status");
        assert_eq!(
            channels[&format!("vservo/{id}/fusion/estimate")].1,
            "vservo.Estimate"
        );
        assert!(channels.contains_key(&format!("vservo/{other}/status")));
        // Live: the statuses of one task, in order, none lost on the way. A
        // realtime task drops a frame that completes after a newer one (the
        // supervisor's rule), so the window is checked against the statuses
        // the task's recording holds, not against consecutive numbers.
        let frames: Vec<u64> = statuses
            .iter()
            .map(|s| s["frame"].as_u64().unwrap())
            .collect();
        let recorded: Vec<Vec<u64>> = [&id, &other]
            .into_iter()
            .map(|task| recorded_status_frames(&up, task))
            .collect();
        assert!(
            recorded
                .iter()
                .any(|r| r.windows(frames.len()).any(|w| w == frames.as_slice())),
            "live {frames:?} is no run of either task's recorded statuses"
        );
        assert!(
            statuses.iter().all(|s| s["state"] == "running"),
            "{statuses:?}"
        );
    });
}

/// The frames of `task`'s statuses in its recording, once its result is in.
fn recorded_status_frames(up: &Up, task: &str) -> Vec<u64> {
    wait_task(up, task, Duration::from_secs(120));
    let file = up.dir.join(format!("{task}.status.mcap"));
    let deadline = Instant::now() + Duration::from_secs(30);
    let bytes = loop {
        let mut r = crate::common::http()
            .get(&up.url(&format!("/api/v1/tasks/{task}/recording")))
            .call()
            .unwrap();
        if r.status().as_u16() == 200 {
            break r
                .body_mut()
                .with_config()
                .limit(1 << 30)
                .read_to_vec()
                .unwrap();
        }
        assert!(
            Instant::now() < deadline,
            "{task}'s recording never finished"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    std::fs::write(&file, &bytes).unwrap();
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    frames = [json.loads(m.data)["frame"]
              for _, c, m in make_reader(f).iter_messages(topics=[sys.argv[2]])]
print(json.dumps(frames))
"#;
    let topic = format!("vservo/{task}/status");
    crate::common::python_json(script, &[file.to_str().unwrap(), &topic])
}
