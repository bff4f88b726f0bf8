//! The episode store: typed per-step fields, crash-safe on disk, window sampling.
//!
//! A store is a directory:
//!
//! ```text
//! schema.json    the fields (name, dtype, per-step shape, compression), written once at creation
//! <field>.seg    one append-only segment per field: every step's bytes, episode after episode
//!                (a compressed field: one checksummed chunk per step, see [`codec`])
//! commits.log    one framed, checksummed record per committed episode (see [`log`])
//! LOCK           held (advisory lock) by the one writer
//! ```
//!
//! Writing an episode appends its steps to the segments; `end_episode` syncs them, then appends
//! the episode's record to the log and syncs that. An episode exists once its record is whole
//! on disk, so a writer killed at any moment leaves every committed episode intact and no
//! partial one visible; the next writer truncates the uncommitted tails. Readers (any number,
//! any process) see the episodes whose records they have read and pick up new ones on
//! `refresh`. Each extent carries a CRC-32, checked by [`store::Store::verify`]; each chunk of a
//! compressed field carries its own, checked on every read before it is decoded.
//!
//! [`memory::MemoryStore`] keeps a bounded ring of episodes in RAM instead (oldest evicted
//! first), for rollouts and deployment; both are a [`source::Source`] for the sampler.

pub mod codec;
pub mod log;
pub mod memory;
pub mod sampler;
pub mod schema;
pub mod source;
pub mod store;
