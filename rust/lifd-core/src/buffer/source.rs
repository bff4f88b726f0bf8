//! What the window sampler needs from a store, on disk or in memory.

use super::schema::Schema;
use crate::Result;

/// A readable set of committed episodes.
pub trait Source: Sync {
    /// The fields.
    fn schema(&self) -> &Schema;
    /// Steps of every visible episode.
    fn lengths(&self) -> Vec<u64>;
    /// Copies steps `start..start + steps` of field `f` of episode `i` into `out`.
    ///
    /// # Errors
    /// An out-of-range request or a failed read.
    fn read(&self, i: usize, f: usize, start: u64, steps: u64, out: &mut [u8]) -> Result<()>;
}
