//! Ingesting a batch of recordings into the library, one input at a time,
//! shared by `mp-ingest` and the Python package.
//!
//! A batch holds the library's lock for its whole run and knows every
//! content hash already stored, so a recording given twice (a file and its
//! copy, a bag directory and its .mcap) is ingested once. An input that
//! fails is that input's error; the batch goes on.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

use mp_library::DemoSample;
use mp_library::store::{Library, Lock, StoreError};

use crate::demos::DemoError;
use crate::mcap_file::McapFile;
use crate::profile::ProfileError;
use crate::session::{SessionError, mcap_files};
use crate::{Profile, Session};

/// Why one input was not ingested.
#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Profile(#[from] ProfileError),
    /// A damaged recording fails for what the damage took away (the task,
    /// the gripper): the damage is the cause, so it comes first, naming
    /// the file it is in (a bag's own storage file, too).
    #[error("{damage}; so {error}")]
    Damaged { error: DemoError, damage: String },
    #[error(transparent)]
    Demo(#[from] DemoError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// How a batch treats its inputs.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// One profile for every input; without it each recording's own
    /// `X.profile.toml` is used when there is one.
    pub profile: Option<Profile>,
    /// Task name, overriding the recording's.
    pub task: Option<String>,
    /// Ingest even recordings already in the library.
    pub force: bool,
    /// Derive everything, write nothing (and take no lock).
    pub dry_run: bool,
    /// The segmentation asked for, over every profile's.
    pub segment: Option<crate::segment::Mode>,
}

/// What became of one input.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Its content hash is in the library already.
    Known { hash: String },
    /// Its samples, written to `path` (`None` on a dry run).
    Ingested {
        hash: String,
        path: Option<PathBuf>,
        samples: usize,
        steps: usize,
        points: usize,
    },
}

/// A batch in progress: the library, its lock and the hashes it holds.
pub struct Batch {
    library: Library,
    lock: Option<Lock>,
    known: BTreeSet<String>,
    options: Options,
    now_ms: i64,
    count: usize,
}

/// The content hash of a recording: its files as the session reads them
/// (a bag's metadata.yaml list), so stray files beside it change nothing.
pub fn source_hash(path: &Path) -> Result<String, SessionError> {
    let (files, _) = mcap_files(path)?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    for f in files {
        McapFile::hash_into(&f, &mut h).map_err(|source| {
            SessionError::Io(mp_library::IoError {
                path: f.clone(),
                source,
            })
        })?;
    }
    Ok(format!("{:016x}", h.digest()))
}

impl Batch {
    /// Opens `library` for a batch, waiting up to `wait` for another
    /// ingest's lock.
    pub fn open(library: &Path, options: Options, wait: Duration) -> Result<Self, StoreError> {
        let library = Library::new(library);
        let lock = if options.dry_run {
            None
        } else {
            Some(library.lock(wait)?)
        };
        let known = library.source_hashes()?;
        let now_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as i64)
            .unwrap_or(0);
        Ok(Self {
            library,
            lock,
            known,
            options,
            now_ms,
            count: 0,
        })
    }

    /// Ingests one input. `say` hears what a user should see on the way:
    /// the profile used, the session's warnings, each step found.
    pub fn ingest(&mut self, input: &Path, say: &mut dyn FnMut(String)) -> Result<Outcome, BatchError> {
        let k = self.count;
        self.count += 1;
        let hash = source_hash(input)?;
        if self.known.contains(&hash) && !self.options.force {
            return Ok(Outcome::Known { hash });
        }
        let (profile, beside) = Profile::for_recording(self.options.profile.as_ref(), input)?;
        let profile = profile.segmenting(self.options.segment);
        if let Some(p) = beside {
            say(format!("profile: {} (beside the recording)", p.display()));
        }
        let session = Session::open(input, &profile)?;
        for w in &session.warnings {
            say(format!("warning: {w}"));
        }
        let demo = crate::demos::demonstration(
            &session,
            &profile,
            self.options.task.as_deref(),
            &input.display().to_string(),
            &hash,
            self.now_ms,
        )
        .map_err(|error| match session.damage.first() {
            Some(w) => BatchError::Damaged {
                error,
                damage: w.clone(),
            },
            None => error.into(),
        })?;
        for w in &demo.warnings {
            say(format!("warning: {w}"));
        }
        for s in demo.samples.iter().filter(|s| s.phase == mp_library::Phase::Pick) {
            say(format!(
                "step {}: {} ({} points) onto {}",
                s.step,
                s.object,
                s.part_b.len(),
                s.placement
            ));
        }
        let name = if self.known.contains(&hash) {
            format!("{hash}-{}-{k}", self.now_ms)
        } else {
            hash.clone()
        };
        let path = self.write(&name, &demo.samples)?;
        self.known.insert(hash.clone());
        Ok(Outcome::Ingested {
            hash,
            path,
            samples: demo.samples.len(),
            steps: demo.steps.len(),
            points: demo.samples.iter().map(|s| s.part_a.len() + s.part_b.len()).sum(),
        })
    }

    fn write(&self, name: &str, samples: &[DemoSample]) -> Result<Option<PathBuf>, StoreError> {
        let Some(lock) = &self.lock else {
            return Ok(None);
        };
        let task = samples.first().map(|s| s.task.clone()).unwrap_or_default();
        self.library.append(&task, name, samples, lock).map(Some)
    }
}
