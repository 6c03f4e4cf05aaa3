//! The dashboard in real headless Chromium, driven over WebDriver
//! (chromedriver): start a task from the form, watch the plots fill and the
//! images carry the detected LEDs, save a screenshot.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use serde_json::{Value, json};

use crate::common::{Up, free_port, http};

/// A chromedriver process and one headless Chromium session.
struct Browser {
    driver: Child,
    base: String,
    agent: ureq::Agent,
}

impl Browser {
    fn start() -> Browser {
        let port = free_port();
        let driver = Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| {
                panic!(
                    "chromedriver does not run ({e}): {} (or apt-get install chromium chromium-driver)",
                    crate::common::SETUP
                )
            });
        let agent = http();
        let root = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(20);
        while agent.get(&format!("{root}/status")).call().is_err() {
            assert!(Instant::now() < deadline, "chromedriver did not start");
            std::thread::sleep(Duration::from_millis(100));
        }
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": chromium(),
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                         "--disable-dev-shm-usage", "--window-size=1400,1150"]
            }
        }}});
        let mut r = agent
            .post(&format!("{root}/session"))
            .send_json(&caps)
            .unwrap();
        let v: Value = r.body_mut().read_json().unwrap();
        let session = v["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no browser session: {v}"))
            .to_string();
        Browser {
            driver,
            base: format!("{root}/session/{session}"),
            agent,
        }
    }

    fn call(&self, method: &str, path: &str, body: Value) -> Value {
        let url = format!("{}{path}", self.base);
        let mut r = match method {
            "GET" => self.agent.get(&url).call(),
            _ => self.agent.post(&url).send_json(&body),
        }
        .unwrap();
        let v: Value = r.body_mut().read_json().unwrap();
        assert!(v["value"].get("error").is_none(), "{path}: {v}");
        v["value"].clone()
    }

    fn element(&self, css: &str) -> String {
        let v = self.call(
            "POST",
            "/element",
            json!({"using": "css selector", "value": css}),
        );
        // The W3C element reference is the object's one value.
        let reference = v.as_object().and_then(|o| o.values().next());
        reference
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("{css}: {v}"))
            .to_string()
    }

    fn script(&self, js: &str) -> Value {
        self.call("POST", "/execute/sync", json!({"script": js, "args": []}))
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.agent.delete(&self.base).call();
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// Debian's `chromium`, or another on the PATH.
fn chromium() -> String {
    [
        "/usr/bin/chromium",
        "/usr/bin/chromium-browser",
        "/usr/bin/google-chrome",
    ]
    .into_iter()
    .find(|p| std::path::Path::new(p).exists())
    .unwrap_or("chromium")
    .to_string()
}

#[test]
fn the_dashboard_starts_a_task_from_its_form_and_plots_it_live() {
    let _cores = crate::common::shared();
    let up = Up::local(&[]);
    let browser = Browser::start();
    browser.call("POST", "/url", json!({"url": up.url("/")}));
    // A slow link: each image takes longer to arrive than the page's 300 ms
    // refresh, as on a loaded machine or a remote robot. A page that clears
    // a pane before its next image has loaded then never shows one.
    browser.call(
        "POST",
        "/chromium/network_conditions",
        json!({"network_conditions": {"offline": false, "latency": 450,
               "download_throughput": 4_000_000, "upload_throughput": 1_000_000}}),
    );
    let seed = browser.element("#seed");
    browser.call("POST", &format!("/element/{seed}/clear"), json!({}));
    browser.call(
        "POST",
        &format!("/element/{seed}/value"),
        json!({"text": "7"}),
    );
    // A realtime task: the plot must grow while it runs.
    browser.script("document.getElementById('clock').value = 'realtime'; return null;");
    let start = browser.element("#start-button");
    browser.call("POST", &format!("/element/{start}/click"), json!({}));

    let points = || {
        browser
            .script("return Number(document.getElementById('plot-et').dataset.points);")
            .as_u64()
            .unwrap()
    };
    let mut seen = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while seen.len() < 3 {
        let n = points();
        if n > 0 && seen.last() != Some(&n) {
            seen.push(n);
        }
        assert!(
            Instant::now() < deadline,
            "the plot did not update: {seen:?}"
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    assert!(seen.windows(2).all(|w| w[1] > w[0]), "{seen:?}");
    // The task the form started, in the list and the API.
    let (_, tasks) = crate::common::get(&up.url("/api/v1/tasks"));
    let task = &tasks[0];
    assert_eq!(task["seed"], 7);
    let id = task["id"].as_str().unwrap();
    assert_eq!(
        browser.script("return document.getElementById('selected').textContent;"),
        id
    );
    let rows = browser.script("return document.querySelectorAll('#task-list tbody tr').length;");
    assert_eq!(rows, 1);
    // Both images, with detected LEDs and the estimated gripper over them.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let drawn = browser.script(
            "return ['cam-left', 'cam-right'].map(id => { const s = document.getElementById(id); \
             return [s.querySelectorAll('image').length, s.querySelectorAll('circle.detected').length, \
             s.querySelectorAll('circle.estimated').length]; });",
        );
        let ok = drawn
            .as_array()
            .unwrap()
            .iter()
            .all(|c| c[0] == 1 && c[1].as_u64() >= Some(3) && c[2].as_u64() >= Some(3));
        if ok {
            break;
        }
        assert!(Instant::now() < deadline, "images not drawn: {drawn}");
        std::thread::sleep(Duration::from_millis(300));
    }
    std::thread::sleep(Duration::from_millis(1500));
    let shot = browser.call("GET", "/screenshot", json!({}));
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot.as_str().unwrap())
        .unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    std::fs::write(&path, &png).unwrap();
    eprintln!("dashboard screenshot: {}", path.display());
    let image = image::load_from_memory(&png).unwrap().to_rgb8();
    assert!(image.width() >= 1000, "{}", image.width());
    // The camera panes show the rendered scene behind the overlays, not a
    // black box: the backdrop's greys and the table's green, few pixels dark.
    let rects = browser.script(
        "const r = window.devicePixelRatio; return ['cam-left', 'cam-right'].map(id => { \
         const b = document.getElementById(id).getBoundingClientRect(); \
         return [b.left * r, b.top * r, b.width * r, b.height * r]; });",
    );
    for (side, rect) in ["left", "right"].iter().zip(rects.as_array().unwrap()) {
        let [x, y, w, h] = [0, 1, 2, 3].map(|i| rect[i].as_f64().unwrap().round() as u32);
        assert!(w > 100 && h > 80, "{side} pane is {w}x{h}");
        // Inside the pane, clear of its border.
        let (x1, y1) = (
            (x + w - 4).min(image.width()),
            (y + h - 4).min(image.height()),
        );
        let (mut dark, mut sum, mut n) = (0u64, 0u64, 0u64);
        for py in y + 4..y1 {
            for px in x + 4..x1 {
                let p = image.get_pixel(px, py).0;
                let brightest = p.iter().copied().max().unwrap();
                dark += u64::from(brightest < 25);
                sum += p.iter().map(|&v| u64::from(v)).sum::<u64>();
                n += 3;
            }
        }
        let (dark_share, mean) = (dark as f64 / (n / 3) as f64, sum as f64 / n as f64);
        assert!(
            dark_share < 0.2 && mean > 40.0,
            "the {side} camera pane is dark ({:.0} % of its pixels, mean {mean:.0}): \
             its image did not show; see {}",
            dark_share * 100.0,
            path.display()
        );
    }
}
