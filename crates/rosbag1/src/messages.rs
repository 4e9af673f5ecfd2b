//! The message iterator: a k-way merge over chunks in log-time order.
//!
//! Chunks may overlap in time or be stored out of time order, so messages
//! cannot simply be read chunk after chunk. Chunks are visited by start
//! time; a chunk is read (and decompressed) only once the merge reaches its
//! start time, and a heap yields the earliest message among the chunks read
//! so far. A chunk is dropped when its last message has been yielded, so at
//! any moment only the chunks overlapping the current time are in memory.

use std::cmp::Ordering;
use std::collections::binary_heap::PeekMut;
use std::collections::{BinaryHeap, HashSet};
use std::io::{Read, Seek};
use std::iter::FusedIterator;

use bytes::Bytes;

use crate::chunk::Entry;
use crate::{Bag, Error};

/// One message, still serialized.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawMessage {
    /// The connection id (see [`Bag::connection`]).
    pub connection: u32,
    /// Log time (when the recorder received it), ns since the epoch.
    pub time_ns: u64,
    /// The serialized message: a slice of the chunk's decompressed data,
    /// shared, not copied.
    pub data: Bytes,
}

/// A chunk being merged: its data and its wanted messages, sorted by time.
struct Cursor {
    data: Bytes,
    entries: Vec<Entry>,
    /// Index of the next entry to yield; always within `entries`.
    next: usize,
    /// Time of that entry (cached for the heap order).
    time_ns: u64,
    /// File offset of the chunk, to break time ties in file order.
    chunk_pos: u64,
}

impl Cursor {
    fn key(&self) -> (u64, u64, usize) {
        (self.time_ns, self.chunk_pos, self.next)
    }
}

impl PartialEq for Cursor {
    fn eq(&self, other: &Self) -> bool {
        self.key() == other.key()
    }
}

impl Eq for Cursor {}

impl PartialOrd for Cursor {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Cursor {
    /// Reversed, so the `BinaryHeap` (a max-heap) pops the earliest message:
    /// by time, then chunk file offset, then position in the chunk.
    fn cmp(&self, other: &Self) -> Ordering {
        other.key().cmp(&self.key())
    }
}

/// Iterator over a bag's messages in log-time order, from
/// [`Bag::messages`] or [`Bag::messages_filtered`].
///
/// Ends after the first `Err`.
pub struct Messages<'a, R> {
    bag: BagHandle<'a, R>,
    /// Wanted connection ids; `None`: all.
    wanted: Option<HashSet<u32>>,
    /// Indices into `bag.chunks` still to read, by start time then offset.
    order: Vec<usize>,
    next_chunk: usize,
    heap: BinaryHeap<Cursor>,
    /// Damage found by the scan at open, yielded after the last message.
    damage: Option<Error>,
    done: bool,
}

/// The bag a [`Messages`] reads: borrowed from the caller, or owned (so the iterator can
/// outlive the scope that opened the bag, e.g. be boxed and handed on).
enum BagHandle<'a, R> {
    Borrowed(&'a mut Bag<R>),
    Owned(Box<Bag<R>>),
}

impl<R> std::ops::Deref for BagHandle<'_, R> {
    type Target = Bag<R>;
    fn deref(&self) -> &Bag<R> {
        match self {
            BagHandle::Borrowed(bag) => bag,
            BagHandle::Owned(bag) => bag,
        }
    }
}

impl<R> std::ops::DerefMut for BagHandle<'_, R> {
    fn deref_mut(&mut self) -> &mut Bag<R> {
        match self {
            BagHandle::Borrowed(bag) => bag,
            BagHandle::Owned(bag) => bag,
        }
    }
}

impl<'a, R: Read + Seek> Messages<'a, R> {
    pub(crate) fn new(bag: &'a mut Bag<R>, wanted: Option<HashSet<u32>>) -> Self {
        Self::with_handle(BagHandle::Borrowed(bag), wanted)
    }

    pub(crate) fn owned(bag: Bag<R>, wanted: Option<HashSet<u32>>) -> Messages<'static, R> {
        Messages::with_handle(BagHandle::Owned(Box::new(bag)), wanted)
    }

    fn with_handle(bag: BagHandle<'a, R>, wanted: Option<HashSet<u32>>) -> Self {
        let mut order: Vec<usize> = (0..bag.chunks.len())
            .filter(|&i| match (&wanted, bag.chunks.get(i)) {
                (None, _) => true,
                // Skip chunks the index says hold none of the wanted
                // connections: they are never read.
                (Some(w), Some(c)) => c.message_counts.iter().any(|(id, _)| w.contains(id)),
                (Some(_), None) => false,
            })
            .collect();
        order.sort_by_key(|&i| bag.chunks.get(i).map(|c| (c.start_ns, c.position)));
        let damage = bag.damage.clone();
        Messages {
            bag,
            wanted,
            order,
            next_chunk: 0,
            heap: BinaryHeap::new(),
            damage,
            done: false,
        }
    }

    /// The bag being read (for its connections).
    pub fn bag(&self) -> &Bag<R> {
        &self.bag
    }

    /// Reads the next chunk in start-time order into the heap.
    fn load(&mut self, index: usize) -> Result<(), Error> {
        let wanted = &self.wanted;
        let (data, entries) = self
            .bag
            .load_chunk(index, |id| wanted.as_ref().is_none_or(|w| w.contains(&id)))?;
        if let Some(first) = entries.first() {
            self.heap.push(Cursor {
                time_ns: first.time_ns,
                data,
                entries,
                next: 0,
                chunk_pos: self.bag.chunks.get(index).map_or(0, |c| c.position),
            });
        }
        Ok(())
    }
}

impl<R: Read + Seek> Iterator for Messages<'_, R> {
    type Item = Result<RawMessage, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        // Read every chunk that starts at or before the earliest message in
        // hand: it may hold an earlier message (or an equal time earlier in
        // the file). Once the next chunk starts later, the heap's top is the
        // earliest message left in the bag.
        while let Some(&index) = self.order.get(self.next_chunk) {
            let start = self.bag.chunks.get(index).map_or(0, |c| c.start_ns);
            if self.heap.peek().is_some_and(|top| start > top.time_ns) {
                break;
            }
            self.next_chunk += 1;
            if let Err(e) = self.load(index) {
                self.done = true;
                self.heap.clear();
                return Some(Err(e));
            }
        }
        let Some(mut top) = self.heap.peek_mut() else {
            self.done = true;
            return self.damage.take().map(Err);
        };
        let Some(&entry) = top.entries.get(top.next) else {
            // Unreachable: cursors are only kept while they have entries.
            PeekMut::pop(top);
            self.done = true;
            return None;
        };
        let message = RawMessage {
            connection: entry.conn,
            time_ns: entry.time_ns,
            data: top.data.slice(entry.start..entry.end),
        };
        top.next += 1;
        match top.entries.get(top.next) {
            // Re-sifts the cursor when `top` is dropped.
            Some(next) => top.time_ns = next.time_ns,
            None => {
                PeekMut::pop(top);
            }
        }
        Some(Ok(message))
    }
}

impl<R: Read + Seek> FusedIterator for Messages<'_, R> {}
