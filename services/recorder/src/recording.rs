//! One task's MCAP file, the recording that stops at its first write
//! failure, and where a spec's file may go.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use vservo_schemas::messages::{Recorded, TaskSpec};

use crate::*;

/// An open MCAP file of one task.
pub struct Recording {
    layout: Layout<McapSink>,
    path: PathBuf,
}

impl Recording {
    pub fn create(path: &Path, spec: &TaskSpec) -> Result<Recording> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the recordings folder {}", dir.display()))?;
        }
        let mut sink = McapSink::create(path, "")?;
        let metadata = [
            ("task_id", spec.id.clone()),
            ("controller", spec.controller.name().to_string()),
            ("seed", spec.seed.to_string()),
            (
                "clock",
                serde_json::to_string(&spec.clock)?
                    .trim_matches('"')
                    .to_string(),
            ),
            ("scenario", serde_json::to_string(&spec.scenario)?),
            ("vservo_version", env!("CARGO_PKG_VERSION").to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        sink.writer.write_metadata(&mcap::records::Metadata {
            name: "vservo.task".into(),
            metadata,
        })?;
        Ok(Recording {
            layout: Layout::new(sink, &spec.scenario.head),
            path: path.to_path_buf(),
        })
    }

    /// Writes one sample (and what it derives).
    pub fn write(&mut self, s: &Sample) -> Result<()> {
        self.layout.write(s)
    }

    /// Writes the summary and index, and closes the file.
    pub fn finish(mut self) -> Result<Recorded> {
        self.layout
            .sink
            .writer
            .finish()
            .context("finishing the MCAP file")?;
        Ok(self.recorded(None))
    }

    fn recorded(&self, error: Option<String>) -> Recorded {
        Recorded {
            path: self.path.display().to_string(),
            messages: self.layout.messages,
            bytes: std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0),
            error,
        }
    }
}

/// A task's recording that stops writing at its first failure (a full disk)
/// and says so when finished: the task goes on without it, and the file keeps
/// its complete chunks.
pub(crate) struct Guarded {
    pub(crate) rec: Recording,
    pub(crate) broken: Option<String>,
}

impl Guarded {
    pub(crate) fn write(&mut self, s: &Sample) {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Record);
        if self.broken.is_some() {
            return;
        }
        if let Err(e) = self.rec.write(s) {
            tracing::error!(path = %self.rec.path.display(), "the recording stops here: {e:#}");
            self.broken = Some(format!("{e:#}"));
        }
    }

    pub(crate) fn finish(self) -> Recorded {
        let Guarded { rec, broken } = self;
        if let Some(e) = broken {
            return rec.recorded(Some(e));
        }
        let path = rec.path.clone();
        let messages = rec.layout.messages;
        rec.finish().unwrap_or_else(|e| Recorded {
            path: path.display().to_string(),
            messages,
            bytes: std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0),
            error: Some(format!("{e:#}")),
        })
    }
}

/// Where a task's recording goes: the path its spec asks for if that lies
/// inside `dir`, else `<dir>/<task_id>.mcap`. A spec comes from any peer, so
/// it never names a file outside the recorder's folder.
pub fn path_of(spec: &TaskSpec, dir: &Path) -> PathBuf {
    let default = dir.join(format!("{}.mcap", spec.id));
    let Some(asked) = spec.recording.as_deref() else {
        return default;
    };
    match inside(Path::new(asked), dir) {
        Some(path) => path,
        None => {
            tracing::warn!(task = %spec.id, asked, "the recording asked for lies outside {}; writing {}", dir.display(), default.display());
            default
        }
    }
}

/// `path` under `dir`, if it names a file there: compared lexically, with no
/// `..`, `.` or root past `dir`, ending `.mcap`.
pub(crate) fn inside(path: &Path, dir: &Path) -> Option<PathBuf> {
    let (path, base) = (
        std::path::absolute(path).ok()?,
        std::path::absolute(dir).ok()?,
    );
    let rest = path.strip_prefix(&base).ok()?;
    let plain = rest
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)));
    (plain && rest.extension().is_some_and(|e| e == "mcap")).then(|| dir.join(rest))
}
