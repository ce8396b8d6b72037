//! The replay buffer that makes online training as good as offline.
//!
//! The paper trains offline for many epochs. Online, each accepted sample is
//! stored in a bounded replay buffer, and every new sample is followed by
//! `revisit_per_sample` further EKF updates on buffered samples, taken by a
//! cursor that cycles through the whole buffer. The buffer is split into
//! heading sectors (of the raw heading), each a ring of the most recent
//! samples in that sector: a long straight leg then refreshes only its own
//! sector instead of flushing the rest of the circle out of the buffer, so
//! the revisits keep the whole lap in the model. The cost per `train` call is
//! bounded: `1 + revisit_per_sample` updates of O((3s + 1)²), twice that
//! for samples near the seam. A rejected sample is neither stored nor
//! followed by revisits: the model is left exactly as it was.

use serde::{Deserialize, Serialize};

/// One stored training sample: the normalised input and its reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct Sample {
    pub(super) u: f64,
    pub(super) reference_rad: f64,
}

/// Replay buffer: `sectors` rings of `per_sector` slots, laid out
/// contiguously, and a cursor that visits every filled slot in turn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct ReplayBuffer {
    pub(super) per_sector: usize,
    slots: Vec<Sample>,
    /// Filled slots in each sector.
    pub(super) len: Vec<usize>,
    /// Next slot to overwrite in each sector (the oldest once full).
    next: Vec<usize>,
    /// Flat index of the next slot to revisit.
    pub(super) cursor: usize,
}

impl ReplayBuffer {
    pub(super) fn new(capacity: usize, sectors: usize) -> Self {
        let per_sector = capacity / sectors.max(1);
        ReplayBuffer {
            per_sector,
            slots: vec![Sample::default(); per_sector * sectors],
            len: vec![0; sectors],
            next: vec![0; sectors],
            cursor: 0,
        }
    }

    pub(super) fn sectors(&self) -> usize {
        self.len.len()
    }

    pub(super) fn push(&mut self, sector: usize, s: Sample) {
        if self.per_sector == 0 || sector >= self.sectors() {
            return;
        }
        let at = self.next[sector];
        self.slots[sector * self.per_sector + at] = s;
        self.next[sector] = (at + 1) % self.per_sector;
        self.len[sector] = (self.len[sector] + 1).min(self.per_sector);
    }

    /// The next filled slot after the cursor; at most one jump per sector.
    pub(super) fn next_revisit(&mut self) -> Option<Sample> {
        let total = self.slots.len();
        if total == 0 {
            return None;
        }
        for _ in 0..=self.sectors() {
            let sector = self.cursor / self.per_sector;
            if self.cursor % self.per_sector < self.len[sector] {
                let s = self.slots[self.cursor];
                self.cursor = (self.cursor + 1) % total;
                return Some(s);
            }
            self.cursor = ((sector + 1) % self.sectors()) * self.per_sector;
        }
        None
    }

    pub(super) fn is_consistent(&self) -> bool {
        let sectors = self.sectors();
        sectors >= 1
            && self.next.len() == sectors
            && self.slots.len() == self.per_sector * sectors
            && (self.slots.is_empty() || self.cursor < self.slots.len())
            && self.len.iter().all(|&l| l <= self.per_sector)
            && self.next.iter().all(|&n| n < self.per_sector.max(1))
            && self
                .slots
                .iter()
                .all(|s| s.u.is_finite() && s.reference_rad.is_finite())
    }
}
