//! A SEQUENCE stream's memory: what the engine keeps of its last frames
//! (`Engine::sequence_memory`: their image tokens, or their few summary
//! tokens where the bundle has a `sequence_summaries` stage), not the
//! images, so each new frame costs one image encode.

use std::collections::VecDeque;
use std::sync::Arc;

use crate::engine::Tokens;

pub struct TokenRing {
    capacity: usize,
    frames: VecDeque<Arc<Tokens>>,
}

impl TokenRing {
    /// `capacity` frames in all, the one being localized included.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        TokenRing { capacity, frames: VecDeque::with_capacity(capacity) }
    }

    /// The earlier frames a new frame is aggregated with, oldest first.
    pub fn history(&self) -> Vec<Arc<Tokens>> {
        let skip = (self.frames.len() + 1).saturating_sub(self.capacity);
        self.frames.iter().skip(skip).cloned().collect()
    }

    pub fn push(&mut self, tokens: Arc<Tokens>) {
        // Only capacity - 1 frames are ever needed as history.
        while self.frames.len() + 1 >= self.capacity.max(2) && !self.frames.is_empty() {
            self.frames.pop_front();
        }
        if self.capacity > 1 {
            self.frames.push_back(tokens);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: f32) -> Arc<Tokens> {
        Arc::new(Tokens::new(1, 1, vec![v]))
    }

    #[test]
    fn history_grows_to_capacity_minus_one_and_slides() {
        let mut ring = TokenRing::new(3);
        let mut used = Vec::new();
        for i in 0..6 {
            let h = ring.history();
            used.push(h.len() + 1);
            if i >= 2 {
                assert_eq!(h.iter().map(|x| x.data()[0]).collect::<Vec<_>>(), [(i - 2) as f32, (i - 1) as f32]);
            }
            ring.push(t(i as f32));
        }
        assert_eq!(used, [1, 2, 3, 3, 3, 3]);
    }

    #[test]
    fn capacity_one_keeps_nothing() {
        let mut ring = TokenRing::new(1);
        ring.push(t(1.0));
        assert!(ring.history().is_empty());
    }
}
