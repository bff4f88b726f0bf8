//! The in-memory store with a bounded capacity: the online memory of rollouts and deployment.
//! When a commit would exceed the capacity, the oldest episodes are evicted first. Every field is
//! kept uncompressed here (a field's compression only applies on disk).

use std::collections::VecDeque;

use super::schema::Schema;
use super::source::Source;
use crate::{Error, InputError, Result, StoreError};

#[derive(Debug)]
struct Episode {
    meta: serde_json::Value,
    steps: u64,
    data: Vec<Vec<u8>>,
}

/// A bounded ring of episodes in RAM, with the same write and read calls as the disk store.
#[derive(Debug)]
pub struct MemoryStore {
    schema: Schema,
    capacity: usize,
    episodes: VecDeque<Episode>,
    evicted: u64,
    open: Option<Episode>,
}

impl MemoryStore {
    /// An empty store that keeps at most `capacity` committed episodes.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for a zero capacity.
    pub fn new(schema: Schema, capacity: usize) -> Result<Self> {
        if capacity == 0 {
            return Err(InputError::InvalidArgument(
                "capacity must be at least one episode".into(),
            )
            .into());
        }
        Ok(Self {
            schema,
            capacity,
            episodes: VecDeque::new(),
            evicted: 0,
            open: None,
        })
    }

    /// The most episodes kept.
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// How many episodes were evicted so far; episode `i` here was the `evicted + i`-th
    /// committed one.
    #[must_use]
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    /// Metadata of episode `i`.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] when `i` is out of range.
    pub fn meta(&self, i: usize) -> Result<&serde_json::Value> {
        self.get(i).map(|e| &e.meta)
    }

    fn get(&self, i: usize) -> Result<&Episode> {
        self.episodes.get(i).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "episode index {i} is out of range; the store holds {} episodes",
                self.episodes.len()
            )))
        })
    }

    /// Starts an episode.
    ///
    /// # Errors
    /// [`StoreError::State`] when one is already open.
    pub fn begin_episode(&mut self, meta: serde_json::Value) -> Result<()> {
        if self.open.is_some() {
            return Err(StoreError::State(
                "an episode is already open; end_episode() or abort_episode() first".into(),
            )
            .into());
        }
        let data = vec![Vec::new(); self.schema.fields.len()];
        self.open = Some(Episode {
            meta,
            steps: 0,
            data,
        });
        Ok(())
    }

    /// Appends `steps` steps (see [`super::store::Store::append`]); a rejected call stores
    /// nothing.
    ///
    /// # Errors
    /// As the disk store's `append`.
    pub fn append(&mut self, fields: &[&[u8]], steps: u64) -> Result<()> {
        let first = self.open.as_ref().map(|o| o.steps);
        self.schema.check_steps(fields, steps, first)?;
        let open = self.open.as_mut().ok_or_else(|| {
            Error::Store(StoreError::State(
                "append outside an episode; call begin_episode(meta) first".into(),
            ))
        })?;
        for (buf, bytes) in open.data.iter_mut().zip(fields) {
            buf.extend_from_slice(bytes);
        }
        open.steps += steps;
        Ok(())
    }

    /// Commits the open episode, evicting the oldest ones beyond the capacity; returns the
    /// episode's index among those kept.
    ///
    /// # Errors
    /// [`StoreError::State`] outside an episode or for an episode without steps.
    pub fn end_episode(&mut self) -> Result<u64> {
        let Some(open) = self.open.take() else {
            return Err(StoreError::State("end_episode without begin_episode".into()).into());
        };
        if open.steps == 0 {
            self.open = Some(open);
            return Err(StoreError::State(
                "the open episode has no steps; append at least one, or abort_episode()".into(),
            )
            .into());
        }
        self.episodes.push_back(open);
        while self.episodes.len() > self.capacity {
            self.episodes.pop_front();
            self.evicted += 1;
        }
        Ok(self.episodes.len() as u64 - 1)
    }

    /// Drops the open episode.
    ///
    /// # Errors
    /// [`StoreError::State`] outside an episode.
    pub fn abort_episode(&mut self) -> Result<()> {
        self.open.take().map(|_| ()).ok_or_else(|| {
            Error::Store(StoreError::State(
                "abort_episode without begin_episode".into(),
            ))
        })
    }

    /// Whether an episode is open.
    #[must_use]
    pub fn in_episode(&self) -> bool {
        self.open.is_some()
    }
}

impl Source for MemoryStore {
    fn schema(&self) -> &Schema {
        &self.schema
    }

    fn lengths(&self) -> Vec<u64> {
        self.episodes.iter().map(|e| e.steps).collect()
    }

    fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()> {
        let e = self.get(i)?;
        let field = self.schema.fields.get(f).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "field index {f} is out of range; the store has {} fields",
                self.schema.fields.len()
            )))
        })?;
        let step = field.step_bytes();
        let fits = start
            .checked_add(steps)
            .is_some_and(|end| end <= e.steps && out.len() as u64 == steps * step as u64);
        if !fits {
            return Err(InputError::InvalidArgument(format!(
                "steps {start}..{} of episode {i} (length {}) into {} bytes",
                start.saturating_add(steps),
                e.steps,
                out.len()
            ))
            .into());
        }
        let at = start as usize * step;
        out.copy_from_slice(&e.data[f][at..at + out.len()]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::schema::{DType, Field};
    use super::*;

    fn store(capacity: usize) -> MemoryStore {
        let f = Field {
            name: "x".into(),
            dtype: DType::U8,
            shape: vec![2],
            allow_nan: false,
            compression: super::super::schema::Compression::None,
        };
        MemoryStore::new(Schema::new(vec![f]).unwrap(), capacity).unwrap()
    }

    #[test]
    fn the_oldest_episodes_are_evicted_first() {
        let mut s = store(2);
        for e in 0..5_u8 {
            s.begin_episode(serde_json::json!({ "e": e })).unwrap();
            s.append(&[&[e, e, e, e]], 2).unwrap();
            s.end_episode().unwrap();
        }
        assert_eq!(s.lengths(), vec![2, 2]);
        assert_eq!(s.evicted(), 3);
        assert_eq!(s.meta(0).unwrap()["e"], 3);
        let mut out = [0_u8; 2];
        s.read(1, 0, 1, 1, &mut out).unwrap();
        assert_eq!(out, [4, 4]);
    }

    #[test]
    fn misuse_is_refused() {
        assert!(MemoryStore::new(store(1).schema.clone(), 0).is_err());
        let mut s = store(1);
        assert!(matches!(
            s.append(&[&[1, 2]], 1),
            Err(Error::Store(StoreError::State(_)))
        ));
        s.begin_episode(serde_json::json!({})).unwrap();
        assert!(s.end_episode().is_err());
        assert!(s.append(&[&[1]], 1).is_err());
        s.abort_episode().unwrap();
        assert!(s.abort_episode().is_err());
        assert!(s.read(0, 0, 0, 1, &mut [0; 2]).is_err());
    }
}
