//! Bindings of `lifd_core::buffer`: the on-disk episode store. The Python face is
//! `lifd.data.EpisodeStore`, which checks names, dtypes and shapes before calling in here.

use std::path::PathBuf;

use lifd_core::buffer::memory::MemoryStore;
use lifd_core::buffer::sampler::{draw, gather, Rng, WindowSpec};
use lifd_core::buffer::schema::Schema;
use lifd_core::buffer::source::Source;
use lifd_core::buffer::store::Store;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadwriteArray1};
use pyo3::prelude::*;

use crate::errors::{raise, InvalidInputError, StoreStateError};

fn json_error(what: &str) -> impl FnOnce(serde_json::Error) -> PyErr + '_ {
    move |e| InvalidInputError::new_err(format!("{what} is not valid JSON: {e}"))
}

/// `(episodes, starts)` of drawn windows, as returned to Python.
type Drawn<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

/// On disk, or a bounded ring in memory.
#[allow(clippy::large_enum_variant)] // one per handle; boxing would add an indirection per read
enum Backend {
    Disk(Store),
    Memory(MemoryStore),
}

impl Backend {
    fn source(&self) -> &dyn Source {
        match self {
            Self::Disk(s) => s,
            Self::Memory(m) => m,
        }
    }

    fn disk(&self, what: &str) -> PyResult<&Store> {
        match self {
            Self::Disk(s) => Ok(s),
            Self::Memory(_) => Err(StoreStateError::new_err(format!(
                "an in-memory store has no {what}"
            ))),
        }
    }
}

/// The native episode store (use lifd.data.EpisodeStore).
#[pyclass(name = "EpisodeStore", module = "lifd._core")]
pub struct PyEpisodeStore {
    inner: Backend,
}

fn contiguous<'a>(a: &'a PyReadonlyArray1<'_, u8>, what: &str) -> PyResult<&'a [u8]> {
    a.as_slice()
        .map_err(|_| InvalidInputError::new_err(format!("{what} must be a contiguous uint8 array")))
}

#[pymethods]
impl PyEpisodeStore {
    /// Create a store at path (absent or an empty directory) and open it for writing.
    ///
    /// Args:
    ///     path: directory of the store.
    ///     schema_json: {"version": 1 or 2, "fields": [{"name", "dtype", "shape", "allow_nan",
    ///         "compression" (optional: "lz4")}]}; the version is recomputed from the fields.
    #[staticmethod]
    fn create(py: Python<'_>, path: PathBuf, schema_json: &str) -> PyResult<Self> {
        let schema: Schema = serde_json::from_str(schema_json).map_err(json_error("schema"))?;
        let schema = raise(Schema::new(schema.fields))?;
        let store = py.detach(|| raise(Store::create(&path, schema)))?;
        Ok(Self {
            inner: Backend::Disk(store),
        })
    }

    /// Open an existing store; writable takes the one writer's lock and cuts any uncommitted
    /// tail a killed writer left behind. A damaged log raises CorruptDataError in both modes.
    #[staticmethod]
    #[pyo3(signature = (path, writable = false))]
    fn open(py: Python<'_>, path: PathBuf, writable: bool) -> PyResult<Self> {
        let store = py.detach(|| raise(Store::open(&path, writable)))?;
        Ok(Self {
            inner: Backend::Disk(store),
        })
    }

    /// Rebuild a damaged store's commit log from what its segments prove (deletes nothing);
    /// returns the report as JSON.
    #[staticmethod]
    fn repair(py: Python<'_>, path: PathBuf) -> PyResult<String> {
        let report = py.detach(|| raise(Store::repair(&path)))?;
        Ok(serde_json::to_string(&report).unwrap_or_default())
    }

    /// An in-memory store keeping at most capacity committed episodes (oldest evicted first).
    #[staticmethod]
    fn memory(schema_json: &str, capacity: usize) -> PyResult<Self> {
        let schema: Schema = serde_json::from_str(schema_json).map_err(json_error("schema"))?;
        let schema = raise(Schema::new(schema.fields))?;
        Ok(Self {
            inner: Backend::Memory(raise(MemoryStore::new(schema, capacity))?),
        })
    }

    /// Whether the store lives in memory.
    fn is_memory(&self) -> bool {
        matches!(self.inner, Backend::Memory(_))
    }

    /// Episodes evicted so far (in-memory stores; 0 on disk).
    fn evicted(&self) -> u64 {
        match &self.inner {
            Backend::Memory(m) => m.evicted(),
            Backend::Disk(_) => 0,
        }
    }

    /// Copy steps start.. of field f of episode i into out (flat uint8, a whole number of
    /// steps); every field is checked against its checksums on the way (compressed ones are
    /// then decoded).
    #[pyo3(signature = (i, f, out, start = 0))]
    fn read(
        &self,
        py: Python<'_>,
        i: usize,
        f: usize,
        mut out: PyReadwriteArray1<'_, u8>,
        start: u64,
    ) -> PyResult<()> {
        let src = self.inner.source();
        let field = src.schema().fields.get(f).ok_or_else(|| {
            InvalidInputError::new_err(format!("field index {f} is out of range"))
        })?;
        let step = field.step_bytes();
        let out = out
            .as_slice_mut()
            .map_err(|_| InvalidInputError::new_err("out must be contiguous"))?;
        if out.len() % step != 0 {
            return Err(InvalidInputError::new_err(format!(
                "out holds {} bytes, not a whole number of {step}-byte steps",
                out.len()
            )));
        }
        let steps = (out.len() / step) as u64;
        py.detach(|| raise(src.read(i, f, start, steps, out)))
    }

    /// The schema as JSON.
    fn schema_json(&self) -> String {
        serde_json::to_string(self.inner.source().schema()).unwrap_or_default()
    }

    /// The store's directory (None in memory).
    #[getter]
    fn path(&self) -> Option<PathBuf> {
        self.inner
            .disk("directory")
            .ok()
            .map(|s| s.dir().to_owned())
    }

    fn __len__(&self) -> usize {
        self.inner.source().lengths().len()
    }

    /// Steps of every committed episode, as int64 (E,).
    fn lengths<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let v: Vec<i64> = self
            .inner
            .source()
            .lengths()
            .into_iter()
            .map(|l| l as i64)
            .collect();
        v.into_pyarray(py)
    }

    /// Read episodes committed since the last call; returns the episode count.
    fn refresh(&mut self) -> PyResult<usize> {
        match &mut self.inner {
            Backend::Disk(s) => raise(s.refresh()),
            Backend::Memory(m) => Ok(m.lengths().len()),
        }
    }

    /// Episode i's metadata as JSON.
    fn meta_json(&self, i: usize) -> PyResult<String> {
        match &self.inner {
            Backend::Disk(s) => Ok(raise(s.record(i))?.meta.to_string()),
            Backend::Memory(m) => Ok(raise(m.meta(i))?.to_string()),
        }
    }

    /// (segment path, byte offset, byte length) of field f of episode i.
    fn extent(&self, i: usize, f: usize) -> PyResult<(PathBuf, u64, u64)> {
        let store = self.inner.disk("files")?;
        let r = raise(store.record(i))?;
        let x = r.extents.get(f).ok_or_else(|| {
            InvalidInputError::new_err(format!("field index {f} is out of range"))
        })?;
        Ok((store.segment_path(f), x.offset, x.bytes))
    }

    /// Recompute episode i's checksums; raises CorruptDataError naming the field.
    fn verify(&self, py: Python<'_>, i: usize) -> PyResult<()> {
        match &self.inner {
            Backend::Disk(s) => py.detach(|| raise(s.verify(i))),
            Backend::Memory(m) => raise(m.meta(i).map(|_| ())),
        }
    }

    /// Recompute the checksums of field f of episode i (before handing out a memory map).
    fn verify_field(&self, py: Python<'_>, i: usize, f: usize) -> PyResult<()> {
        match &self.inner {
            Backend::Disk(s) => py.detach(|| raise(s.verify_field(i, f))),
            Backend::Memory(m) => raise(m.meta(i).map(|_| ())),
        }
    }

    /// Start an episode with metadata (a JSON object).
    fn begin_episode(&mut self, meta_json: &str) -> PyResult<()> {
        let meta: serde_json::Value =
            serde_json::from_str(meta_json).map_err(json_error("episode metadata"))?;
        match &mut self.inner {
            Backend::Disk(s) => raise(s.begin_episode(meta)),
            Backend::Memory(m) => raise(m.begin_episode(meta)),
        }
    }

    /// Append steps: fields[k] is the flat uint8 view of schema field k for all of them.
    fn append(
        &mut self,
        py: Python<'_>,
        fields: Vec<PyReadonlyArray1<'_, u8>>,
        steps: u64,
    ) -> PyResult<()> {
        let slices: Vec<&[u8]> = fields
            .iter()
            .map(|a| contiguous(a, "a field"))
            .collect::<PyResult<_>>()?;
        match &mut self.inner {
            Backend::Disk(s) => py.detach(|| raise(s.append(&slices, steps))),
            Backend::Memory(m) => py.detach(|| raise(m.append(&slices, steps))),
        }
    }

    /// Commit the open episode (its bytes, then its record, reach the disk); returns its index.
    fn end_episode(&mut self, py: Python<'_>) -> PyResult<u64> {
        match &mut self.inner {
            Backend::Disk(s) => py.detach(|| raise(s.end_episode())),
            Backend::Memory(m) => raise(m.end_episode()),
        }
    }

    /// Drop the open episode.
    fn abort_episode(&mut self) -> PyResult<()> {
        match &mut self.inner {
            Backend::Disk(s) => raise(s.abort_episode()),
            Backend::Memory(m) => raise(m.abort_episode()),
        }
    }

    /// Drop an open episode and release the writer's lock (reading still works).
    fn close_writer(&mut self) -> PyResult<()> {
        match &mut self.inner {
            Backend::Disk(s) => raise(s.close_writer()),
            Backend::Memory(m) if m.in_episode() => raise(m.abort_episode()),
            Backend::Memory(_) => Ok(()),
        }
    }

    /// Whether an episode is open.
    fn in_episode(&self) -> bool {
        match &self.inner {
            Backend::Disk(s) => s.in_episode(),
            Backend::Memory(m) => m.in_episode(),
        }
    }

    /// Draw windows: returns (episodes, starts), int64 (B,) each; starts < 0 when padded.
    #[pyo3(signature = (batch, length, pad = false, per_episode = false, seed = 0))]
    fn draw<'py>(
        &self,
        py: Python<'py>,
        batch: usize,
        length: u64,
        pad: bool,
        per_episode: bool,
        seed: u64,
    ) -> PyResult<Drawn<'py>> {
        let spec = WindowSpec {
            batch,
            length,
            pad,
            per_episode,
        };
        let lengths = self.inner.source().lengths();
        let (eps, starts) = raise(draw(&lengths, spec, &mut Rng::new(seed)))?;
        let eps: Vec<i64> = eps.into_iter().map(|e| e as i64).collect();
        Ok((eps.into_pyarray(py), starts.into_pyarray(py)))
    }

    /// Copy field f of each window into out (flat uint8, B*T*step bytes) and the existence of
    /// each step into valid (flat bool, B*T); reads run in parallel without the GIL.
    #[allow(clippy::too_many_arguments)] // mirrors the Python call; grouping would not help
    fn gather(
        &self,
        py: Python<'_>,
        f: usize,
        episodes: PyReadonlyArray1<'_, i64>,
        starts: PyReadonlyArray1<'_, i64>,
        length: u64,
        mut out: PyReadwriteArray1<'_, u8>,
        mut valid: PyReadwriteArray1<'_, bool>,
    ) -> PyResult<()> {
        if f >= self.inner.source().schema().fields.len() {
            return Err(InvalidInputError::new_err(format!(
                "field index {f} is out of range"
            )));
        }
        let eps = episodes.as_array();
        if let Some(bad) = eps.iter().find(|&&e| e < 0) {
            return Err(InvalidInputError::new_err(format!(
                "episode index {bad} is negative"
            )));
        }
        let eps: Vec<u64> = eps.iter().map(|&e| e as u64).collect();
        let starts: Vec<i64> = starts.as_array().to_vec();
        let out = out
            .as_slice_mut()
            .map_err(|_| InvalidInputError::new_err("out must be contiguous"))?;
        let valid = valid
            .as_slice_mut()
            .map_err(|_| InvalidInputError::new_err("valid must be contiguous"))?;
        let src = self.inner.source();
        py.detach(|| raise(gather(src, f, &eps, &starts, length, out, valid)))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEpisodeStore>()?;
    Ok(())
}
