//! `vservo bench fuzz`: every decoder a peer or a file can reach, fed
//! mutated copies of real messages. The seeds come from a real recording (a
//! table1 task this command runs, or `--corpus`); each input is a seed put
//! through one to four mutations (bit flips, telling bytes, insertions,
//! deletions, splices, extreme numbers, huge binary lengths). A panic is
//! caught, counted and shown; a decoder may refuse anything, never crash.

use std::io::Cursor;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use vservo_schemas::codec::{self, IMAGE_SCHEMA};
use vservo_schemas::{Preset, Scenario};

/// The decoders, each over its own seeds.
#[derive(Clone, Copy, Debug)]
enum Target {
    /// Every JSON message type over every JSON payload (a peer may put any
    /// bytes on any key).
    Codec,
    /// Image messages and capture pairs.
    Image,
    /// Scenario files and a TaskSpec's scenario.
    Scenario,
    /// The MCAP reader (`vservo analyze`, `vservo replay`).
    Mcap,
}

const TARGETS: [Target; 4] = [Target::Codec, Target::Image, Target::Scenario, Target::Mcap];

impl Target {
    fn name(self) -> &'static str {
        match self {
            Target::Codec => "codec",
            Target::Image => "image",
            Target::Scenario => "scenario",
            Target::Mcap => "mcap",
        }
    }

    /// Feeds one input; true when the decoder took it as valid.
    fn feed(self, input: &[u8]) -> bool {
        match self {
            Target::Codec => {
                let mut any = false;
                for schema in codec::MESSAGES {
                    any |= matches!(codec::validate(schema, input), Some(Ok(())));
                }
                any
            }
            Target::Image => {
                let one = codec::decode_image(input).is_ok();
                codec::decode_pair(input).is_ok() || one
            }
            Target::Scenario => Scenario::from_json(&String::from_utf8_lossy(input)).is_ok(),
            Target::Mcap => match vservo_recorder::read_from(Cursor::new(input), "input") {
                Ok(reader) => {
                    reader.count();
                    true
                }
                Err(_) => false,
            },
        }
    }
}

#[derive(Default)]
struct Tally {
    inputs: u64,
    accepted: u64,
    panics: u64,
    seconds: f64,
    /// The first panics: message and the input's first bytes.
    shown: Vec<serde_json::Value>,
}

pub fn run(inputs: u64, seed: u64, corpus: Option<&Path>, json_out: bool) -> Result<()> {
    anyhow::ensure!(inputs >= 4, "--inputs must be at least 4 (one per decoder)");
    let made;
    let corpus = match corpus {
        Some(p) => p,
        None => {
            made = record_seed_task()?;
            made.path()
        }
    };
    let seeds = Seeds::from_recording(corpus)?;
    let quiet = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let bar = indicatif::ProgressBar::new(inputs);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix:>8} [{bar:40}] {pos}/{len} inputs, {per_sec}, eta {eta}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tallies = Vec::new();
    let mut buf = Vec::new();
    for (k, target) in TARGETS.into_iter().enumerate() {
        bar.set_prefix(target.name());
        let share = inputs / 4 + u64::from((k as u64) < inputs % 4);
        let pool = seeds.of(target);
        let mut tally = Tally::default();
        let t0 = Instant::now();
        for i in 0..share {
            let a = &pool[rng.random_range(0..pool.len())];
            let b = &pool[rng.random_range(0..pool.len())];
            mutate(&mut rng, a, b, &mut buf);
            match catch_unwind(AssertUnwindSafe(|| target.feed(&buf))) {
                Ok(ok) => tally.accepted += u64::from(ok),
                Err(panic) => {
                    tally.panics += 1;
                    if tally.shown.len() < 3 {
                        let message = panic
                            .downcast_ref::<String>()
                            .cloned()
                            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                            .unwrap_or_default();
                        tally.shown.push(json!({
                            "message": message,
                            "len": buf.len(),
                            "head": String::from_utf8_lossy(&buf[..buf.len().min(200)]),
                        }));
                    }
                }
            }
            tally.inputs += 1;
            if i % 1024 == 0 {
                bar.inc(1024.min(share - i));
            }
        }
        tally.seconds = t0.elapsed().as_secs_f64();
        tallies.push((target, tally));
    }
    bar.finish_and_clear();
    std::panic::set_hook(quiet);
    let panics: u64 = tallies.iter().map(|(_, t)| t.panics).sum();
    let doc = json!({
        "seed": seed,
        "inputs": tallies.iter().map(|(_, t)| t.inputs).sum::<u64>(),
        "panics": panics,
        "seeds": TARGETS.map(|t| json!({"target": t.name(), "seeds": seeds.of(t).len()})),
        "targets": tallies.iter().map(|(t, r)| json!({
            "target": t.name(),
            "inputs": r.inputs,
            "accepted": r.accepted,
            "panics": r.panics,
            "inputs_per_s": (r.inputs as f64 / r.seconds.max(1e-9)).round(),
            "first_panics": r.shown,
        })).collect::<Vec<_>>(),
    });
    if json_out {
        println!("{doc}");
    } else {
        for (t, r) in &tallies {
            eprintln!(
                "{:>8}: {} inputs ({} accepted as valid), {} panics, {:.0} inputs/s",
                t.name(),
                r.inputs,
                r.accepted,
                r.panics,
                r.inputs as f64 / r.seconds.max(1e-9)
            );
            for p in &r.shown {
                eprintln!("          panic: {p}");
            }
        }
    }
    anyhow::ensure!(
        panics == 0,
        "{panics} inputs made a decoder panic (shown above)"
    );
    Ok(())
}

/// A recording made for the seeds; its folder goes when dropped.
struct SeedRecording {
    dir: std::path::PathBuf,
    file: std::path::PathBuf,
}

impl SeedRecording {
    fn path(&self) -> &Path {
        &self.file
    }
}

impl Drop for SeedRecording {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs `vservo run --record` (table1, seed 1) as its own process.
fn record_seed_task() -> Result<SeedRecording> {
    let dir = std::env::temp_dir().join(format!("vservo-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let file = dir.join("seeds.mcap");
    let made = SeedRecording {
        dir,
        file: file.clone(),
    };
    eprintln!("vservo bench fuzz: recording a table1 task for the seeds");
    let status = std::process::Command::new(std::env::current_exe()?)
        .args(["run", "--scenario", "table1", "--seed", "1", "--record"])
        .arg(&file)
        .stdout(std::process::Stdio::null())
        .status()
        .context("running vservo run for the seeds")?;
    anyhow::ensure!(
        status.code().is_some_and(|c| c == 0 || c == 3),
        "vservo run --record exited {status}"
    );
    Ok(made)
}

/// Real inputs of each decoder.
struct Seeds {
    json: Vec<Vec<u8>>,
    images: Vec<Vec<u8>>,
    scenarios: Vec<Vec<u8>>,
    mcap: Vec<Vec<u8>>,
}

impl Seeds {
    fn of(&self, t: Target) -> &[Vec<u8>] {
        match t {
            Target::Codec => &self.json,
            Target::Image => &self.images,
            Target::Scenario => &self.scenarios,
            Target::Mcap => &self.mcap,
        }
    }

    /// Up to 8 distinct payloads of each key of a recording; its two first
    /// images and a pair of them; the presets and the task's scenario; and a
    /// small recording of a few of those messages.
    fn from_recording(path: &Path) -> Result<Seeds> {
        let mut reader = vservo_recorder::open(path)?;
        let spec = reader.spec.clone();
        let mut per_key = std::collections::BTreeMap::<String, Vec<Vec<u8>>>::new();
        let mut images = Vec::new();
        for msg in reader.by_ref() {
            let payload = msg.bytes().into_owned();
            if msg.key.contains("/sim/image/") {
                if images.len() < 2 {
                    images.push(payload);
                }
                continue;
            }
            let kept = per_key.entry(msg.key).or_default();
            if kept.len() < 8 && !kept.contains(&payload) {
                kept.push(payload);
            }
        }
        anyhow::ensure!(
            images.len() == 2 && per_key.len() > 5,
            "{} holds too little to seed from (images and JSON messages of a task)",
            path.display()
        );
        images.push(codec::encode_pair(&images[0], &images[1]));
        let json: Vec<Vec<u8>> = per_key.values().flatten().cloned().collect();
        let mut scenarios: Vec<Vec<u8>> = Preset::ALL
            .iter()
            .map(|p| serde_json::to_vec_pretty(&p.scenario()).expect("scenarios serialise"))
            .collect();
        scenarios.push(serde_json::to_vec(&spec.scenario)?);
        let small =
            std::env::temp_dir().join(format!("vservo-fuzz-small-{}.mcap", std::process::id()));
        let mut rec = vservo_recorder::Recording::create(&small, &spec)?;
        let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
        rec.write(&vservo_recorder::Sample {
            key: keys.task().into(),
            schema: None,
            payload: codec::encode(&spec).into(),
            log_time: 0,
        })?;
        for (key, payloads) in per_key.iter().filter(|(k, _)| **k != keys.task()).take(12) {
            rec.write(&vservo_recorder::Sample {
                key: key.clone(),
                schema: None,
                payload: payloads[0].clone().into(),
                log_time: 1,
            })?;
        }
        rec.write(&vservo_recorder::Sample {
            key: keys.image(vservo_schemas::CameraSide::Left).into(),
            schema: Some(IMAGE_SCHEMA.into()),
            payload: images[0][..images[0].len().min(4096)].to_vec().into(),
            log_time: 2,
        })?;
        rec.finish()?;
        let mcap = vec![std::fs::read(&small)?];
        let _ = std::fs::remove_file(&small);
        Ok(Seeds {
            json,
            images,
            scenarios,
            mcap,
        })
    }
}

/// Bytes a parser tends to trip on.
const TELLING: &[u8] = b"\0\xff\x7f\x80\"\\{}[],:-+.eE0123456789 \n";

/// Numbers at the edges of what JSON and the messages hold.
const EXTREMES: &[&str] = &[
    "18446744073709551615",
    "18446744073709551616",
    "-9223372036854775808",
    "4e9",
    "1e308",
    "-1e308",
    "1e999",
    "5e-324",
    "-0",
    "0",
    "NaN",
    "4294967295",
    "4294967296",
    "-1",
    "1.7976931348623157e308",
];

/// `out` = `seed` put through one to four mutations; `other` is spliced from.
fn mutate(rng: &mut ChaCha8Rng, seed: &[u8], other: &[u8], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(seed);
    for _ in 0..rng.random_range(1..=4) {
        let len = out.len();
        let at = if len == 0 {
            0
        } else {
            rng.random_range(0..len)
        };
        match rng.random_range(0..9) {
            0 if len > 0 => out[at] ^= 1 << rng.random_range(0..8),
            1 if len > 0 => out[at] = TELLING[rng.random_range(0..TELLING.len())],
            2 => {
                for _ in 0..rng.random_range(1..=8) {
                    out.insert(at, rng.random());
                }
            }
            3 if len > 0 => {
                let end = (at + rng.random_range(1..=16)).min(len);
                out.drain(at..end);
            }
            4 if len > 0 => {
                let end = (at + rng.random_range(1..=64)).min(len);
                let copy = out[at..end].to_vec();
                let to = rng.random_range(0..=len);
                out.splice(to..to, copy);
            }
            5 => out.truncate(at),
            6 if !other.is_empty() => {
                let from = rng.random_range(0..other.len());
                out.truncate(at);
                out.extend_from_slice(&other[from..]);
            }
            7 => {
                // A number's digits, or the first after `at`, become an extreme.
                if let Some(start) = out[at..].iter().position(u8::is_ascii_digit) {
                    let start = at + start;
                    let end = out[start..]
                        .iter()
                        .position(|b| !(b.is_ascii_digit() || b".eE+-".contains(b)))
                        .map_or(out.len(), |e| start + e);
                    let x = EXTREMES[rng.random_range(0..EXTREMES.len())];
                    out.splice(start..end, x.bytes());
                }
            }
            8 if len >= 8 => {
                // Binary lengths (image headers, pairs, MCAP records).
                let at = rng.random_range(0..=len - 8);
                let v: u64 = match rng.random_range(0..4) {
                    0 => u64::MAX,
                    1 => u32::MAX as u64,
                    2 => 1 << 40,
                    _ => rng.random(),
                };
                let width = if rng.random() { 4 } else { 8 };
                out[at..at + width].copy_from_slice(&v.to_le_bytes()[..width]);
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_deterministic_by_seed_and_change_the_input() {
        let seed = br#"{"frame": 12, "t": 0.48, "side": "left"}"#;
        let run = |s: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(s);
            let mut out = Vec::new();
            (0..200)
                .map(|_| {
                    mutate(&mut rng, seed, b"[1, 2]", &mut out);
                    out.clone()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        let changed = run(7).iter().filter(|m| m.as_slice() != seed).count();
        assert!(changed > 180, "{changed} of 200 changed");
    }
}

/// `vservo bench fuzz`'s arguments.
#[derive(clap::Args)]
pub(crate) struct FuzzArgs {
    /// Inputs in all, shared among the four decoders.
    #[arg(long, default_value_t = 2_000_000)]
    pub(crate) inputs: u64,
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// A recording to take the seeds from (default: a table1 task run now).
    #[arg(long)]
    pub(crate) corpus: Option<std::path::PathBuf>,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: FuzzArgs) -> Result<()> {
    run(a.inputs, a.seed, a.corpus.as_deref(), a.json)
}
