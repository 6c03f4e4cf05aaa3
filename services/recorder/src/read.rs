//! Reading a recording back as a stream, in file order.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use anyhow::{Context, Result};
use vservo_schemas::messages::TaskSpec;

/// The longest record a reader takes, and the most a chunk may decompress
/// to: a chunk is written at 4 MiB, an image pair is under 2 MiB. A crafted
/// length beyond it is an error, not an allocation.
pub const RECORD_LIMIT: usize = 64 << 20;

/// The most messages a file may hold before its task: the recorder writes the
/// task first, but a subscriber may see a few samples before it.
const BEFORE_TASK: usize = 4096;

/// A recording read as a stream, in file order. Its memory is one chunk and
/// the message at hand, however long the file.
pub struct Reader<R: std::io::Read = BufReader<File>> {
    pub spec: TaskSpec,
    early: std::vec::IntoIter<vservo_bus::Incoming>,
    rest: Stream<R>,
}

/// The file's messages past those already read.
pub(crate) struct Stream<R: std::io::Read> {
    mcap: mcap::io::MessageReader<R>,
    result: Option<vservo_schemas::messages::TaskResult>,
    truncated: Option<String>,
    done: bool,
}

/// Opens a recording and reads up to its task. A file that is not MCAP, or
/// holds no task, is an error; a file cut short later gives its complete part
/// and says so in [`Reader::truncated`].
pub fn open(path: &Path) -> Result<Reader> {
    let file =
        File::open(path).with_context(|| format!("opening the recording {}", path.display()))?;
    read_from(BufReader::new(file), &path.display().to_string())
}

/// `open` over any source of bytes; `name` says which in errors.
pub fn read_from<R: std::io::Read>(mut source: R, name: &str) -> Result<Reader<R>> {
    let mut magic = [0u8; 8];
    if source.read_exact(&mut magic).is_err() || magic != *mcap::MAGIC {
        anyhow::bail!("{name} is not an MCAP file (it does not start with the MCAP magic bytes)");
    }
    let options = mcap::sans_io::LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_record_length_limit(RECORD_LIMIT);
    let mut rest = Stream {
        mcap: mcap::io::MessageReader::new_with_options(source, options),
        result: None,
        truncated: None,
        done: false,
    };
    let mut early = Vec::new();
    let spec = loop {
        let Some(msg) = rest.pull() else {
            let why = rest.truncated.map_or(String::new(), |t| format!(": {t}"));
            anyhow::bail!("{name} holds no vservo task{why}");
        };
        let spec = msg.key.ends_with("/task").then(|| msg.decode::<TaskSpec>());
        early.push(msg);
        if let Some(Ok(spec)) = spec {
            break spec;
        }
        if early.len() > BEFORE_TASK {
            anyhow::bail!("{name} holds no vservo task in its first {BEFORE_TASK} messages");
        }
    };
    Ok(Reader {
        spec,
        early: early.into_iter(),
        rest,
    })
}

impl<R: std::io::Read> Reader<R> {
    /// The task's result, once the stream has passed it.
    pub fn result(&self) -> Option<&vservo_schemas::messages::TaskResult> {
        self.rest.result.as_ref()
    }

    /// Why the file ended early, once the stream has reached its end.
    pub fn truncated(&self) -> Option<&str> {
        self.rest.truncated.as_deref()
    }
}

impl<R: std::io::Read> Stream<R> {
    fn pull(&mut self) -> Option<vservo_bus::Incoming> {
        if self.done {
            return None;
        }
        match self.mcap.next() {
            Some(Ok(m)) => {
                let msg = vservo_bus::Incoming {
                    key: m.channel.topic.clone(),
                    payload: m.data.into_owned().into(),
                };
                if msg.key.ends_with("/result")
                    && let Ok(r) = msg.decode()
                {
                    self.result = Some(r);
                }
                Some(msg)
            }
            Some(Err(e)) => {
                self.done = true;
                self.truncated = Some(format!(
                    "the recording ends early ({e}); read what was complete"
                ));
                None
            }
            None => {
                self.done = true;
                None
            }
        }
    }
}

impl<R: std::io::Read> Iterator for Reader<R> {
    type Item = vservo_bus::Incoming;

    fn next(&mut self) -> Option<vservo_bus::Incoming> {
        self.early.next().or_else(|| self.rest.pull())
    }
}
