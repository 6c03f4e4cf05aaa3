//! Mutual TLS and the access list: a split stack whose processes show
//! certificates of one CA, and peers that forge the arm's screws, its status
//! and its result. Only certified peers connect; only control drives the arm.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
};
use serde_json::json;
use vservo_bus::zenoh::Session;
use vservo_schemas::codec::encode;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{ControlScrew, Status, TaskResult, TaskState, Twist};

use crate::common::{Up, free_port, post_task, run_embedded, wait_task, without_id};

/// A CA of the test's own, and certificates it signs.
struct Pki {
    dir: PathBuf,
    ca: Issuer<'static, KeyPair>,
    ca_pem: PathBuf,
}

impl Pki {
    fn new(dir: &Path, name: &str) -> Pki {
        std::fs::create_dir_all(dir).unwrap();
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(DnType::CommonName, format!("{name} CA"));
        let key = KeyPair::generate().unwrap();
        let cert = params.self_signed(&key).unwrap();
        let ca_pem = dir.join(format!("{name}-ca.pem"));
        std::fs::write(&ca_pem, cert.pem()).unwrap();
        Pki {
            dir: dir.to_path_buf(),
            ca: Issuer::new(params, key),
            ca_pem,
        }
    }

    /// A certificate for loopback, named `cn`: its paths (certificate, key).
    fn issue(&self, cn: &str) -> (PathBuf, PathBuf) {
        let mut params =
            CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        params.distinguished_name.push(DnType::CommonName, cn);
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.ca).unwrap();
        let (c, k) = (
            self.dir.join(format!("{cn}.pem")),
            self.dir.join(format!("{cn}.key")),
        );
        std::fs::write(&c, cert.pem()).unwrap();
        std::fs::write(&k, key.serialize_pem()).unwrap();
        (c, k)
    }
}

fn as_str(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn tls_args(ca: &Path, (cert, key): &(PathBuf, PathBuf), acl: &Path) -> Vec<String> {
    [
        "--tls-ca",
        ca.to_str().unwrap(),
        "--tls-cert",
        cert.to_str().unwrap(),
        "--tls-key",
        key.to_str().unwrap(),
        "--acl",
        acl.to_str().unwrap(),
    ]
    .map(String::from)
    .to_vec()
}

/// A session of the test's own, connected to `endpoint` with `identity`.
async fn peer(endpoint: &str, ca: &Path, identity: &(PathBuf, PathBuf), acl: &Path) -> Session {
    let args = vservo_bus::ZenohArgs {
        connect: vec![endpoint.to_string()],
        tls_ca: Some(ca.to_path_buf()),
        tls_cert: Some(identity.0.clone()),
        tls_key: Some(identity.1.clone()),
        acl: Some(acl.to_path_buf()),
        ..Default::default()
    };
    vservo_bus::open(args.config().unwrap()).await.unwrap()
}

/// Whether `session` has reached another process within `within`.
async fn connected(session: &Session, within: Duration) -> bool {
    let until = Instant::now() + within;
    loop {
        if session.info().peers_zid().await.next().is_some() {
            return true;
        }
        if Instant::now() > until {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[test]
fn over_mutual_tls_only_certified_peers_connect_and_only_control_drives_the_arm() {
    // Alone: two stacks and four sessions of its own, on a timed lockstep.
    let _alone = crate::common::exclusive();
    let dir = std::env::temp_dir().join(format!("vservo-pki-{}", std::process::id()));
    let pki = Pki::new(&dir, "vservo");
    let (sensing, brain, eyes, stranger) = (
        pki.issue("sensing"),
        pki.issue("brain"),
        pki.issue("eyes"),
        pki.issue("stranger"),
    );
    let rogue = Pki::new(&dir.join("rogue"), "rogue").issue("brain");
    let acl = dir.join("acl.json");
    std::fs::write(
        &acl,
        json!({
            "sensing": ["sim", "vision"],
            "brain": ["fusion", "control", "supervisor", "record", "api"],
            "eyes": ["vision"],
        })
        .to_string(),
    )
    .unwrap();

    let zenoh = format!("tls/127.0.0.1:{}", free_port());
    let mut a: Vec<String> = ["--services", "sim,vision", "--listen", &zenoh]
        .map(String::from)
        .to_vec();
    a.extend(tls_args(&pki.ca_pem, &sensing, &acl));
    let mut b: Vec<String> = [
        "--services",
        "fusion,control,supervisor,record,api",
        "--connect",
        &zenoh,
        "--http",
        "127.0.0.1:0",
    ]
    .map(String::from)
    .to_vec();
    b.extend(tls_args(&pki.ca_pem, &brain, &acl));
    let _sensing = Up::start(&as_str(&a));
    let rest = Up::start(&as_str(&b));

    let rt = tokio::runtime::Runtime::new().unwrap();
    let (eyes_s, stranger_s, rogue_s) = rt.block_on(async {
        (
            peer(&zenoh, &pki.ca_pem, &eyes, &acl).await,
            peer(&zenoh, &pki.ca_pem, &stranger, &acl).await,
            peer(&zenoh, &pki.ca_pem, &rogue, &acl).await,
        )
    });
    // Without a certificate: TLS to the CA, but nothing to show.
    let bare = rt.block_on(async {
        let mut config = vservo_bus::ZenohArgs::default().config().unwrap();
        for (k, v) in [
            ("connect/endpoints", json!([zenoh])),
            (
                "transport/link/tls/root_ca_certificate",
                json!(pki.ca_pem.display().to_string()),
            ),
        ] {
            config.insert_json5(k, &v.to_string()).unwrap();
        }
        vservo_bus::open(config).await.unwrap()
    });
    rt.block_on(async {
        assert!(connected(&eyes_s, Duration::from_secs(10)).await, "eyes");
        assert!(connected(&stranger_s, Duration::from_secs(10)).await);
        assert!(
            !connected(&rogue_s, Duration::from_secs(3)).await,
            "a certificate of another CA"
        );
        assert!(
            !connected(&bare, Duration::from_secs(1)).await,
            "no certificate"
        );
    });

    drop((rogue_s, bare));
    // Once: before vendor/zenoh-link-tls, a race in the TLS link dropped
    // it in one task of three, and in every one of eight in a loaded CI run.
    let mut split = forged_task(&rt, &rest, [&eyes_s, &stranger_s]);
    let embedded = run_embedded(&["--controller", "hybrid", "--seed", "3"]);
    assert_eq!(split["state"], "converged", "{split}");
    split["recording"] = serde_json::Value::Null;
    assert_eq!(
        without_id(split),
        without_id(embedded),
        "the forgeries changed the task"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A task of `rest` while both peers forge a screw for each of the next
/// frames that would drive the arm away, final statuses and converged
/// results, every 10 ms until it ends. Eyes may publish vision's keys, the
/// stranger nothing.
fn forged_task(
    rt: &tokio::runtime::Runtime,
    rest: &Up,
    forgers: [&Session; 2],
) -> serde_json::Value {
    let id = post_task(rest, &json!({"seed": 3}));
    let keys = TaskKeys::new(&id);
    let forging = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let forgers: Vec<_> = forgers
        .into_iter()
        .map(|s| {
            let (s, keys, forging) = (s.clone(), keys.clone(), forging.clone());
            rt.spawn(async move {
                let mut frame = 0u64;
                while forging.load(std::sync::atomic::Ordering::Relaxed) {
                    let screw = ControlScrew {
                        frame,
                        t: frame as f64 * vservo_sim::FRAME_DT_S,
                        e_screw: Twist {
                            omega: [0.0, 0.0, 0.5],
                            v: [0.1, 0.0, 0.0],
                        },
                        error_m: Some(0.0),
                        error_rad: Some(0.0),
                        converged: true,
                        stale: false,
                        searching: false,
                    };
                    let _ = s.put(keys.screw().as_str(), encode(&screw)).await;
                    if frame % 50 == 49 {
                        let mut status: Status = forged_status();
                        status.frame = frame;
                        let _ = s.put(keys.status().as_str(), encode(&status)).await;
                        let _ = s
                            .put(keys.result().as_str(), encode(&forged_result(&keys)))
                            .await;
                    }
                    frame += 1;
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            })
        })
        .collect();
    let result = wait_task(rest, &id, Duration::from_secs(180));
    forging.store(false, std::sync::atomic::Ordering::Relaxed);
    for f in forgers {
        rt.block_on(f).unwrap();
    }
    result
}

fn forged_status() -> Status {
    serde_json::from_value(json!({
        "frame": 0, "t": 0.0, "state": TaskState::Converged, "e_t_mm": 0.1,
        "e_theta_rad": 0.001, "visible": [6, 6], "gating": "stereo",
    }))
    .expect("a Status from its required fields")
}

fn forged_result(keys: &TaskKeys) -> TaskResult {
    let id = keys.task();
    serde_json::from_value(json!({
        "id": id.split('/').nth(1), "controller": "hybrid", "seed": 3,
        "state": TaskState::Converged, "sim_time_s": 1.0, "frames": 25,
        "e_t_mm": 0.1, "e_theta_rad": 0.001,
    }))
    .expect("a TaskResult from its required fields")
}
