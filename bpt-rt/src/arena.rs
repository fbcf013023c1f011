//! Carving typed buffers out of the caller's byte arena.
//!
//! The same carving code runs twice: in counting mode (no memory, it only adds
//! up sizes) to tell the arena size before a run, and for real inside
//! [`crate::Model::describe`]. So the size reported is the size used.

use crate::error::Error;
use bytemuck::Pod;

/// Alignment of every buffer carved from the arena.
pub const ALIGN: usize = 16;

/// Splits typed, 16-byte aligned buffers off the front of a byte slice.
pub struct Carver<'a> {
    buf: Option<&'a mut [u8]>,
    /// Offset of `buf`'s start from the arena start.
    pos: usize,
    /// Highest offset reached by this carver or any of its sub-carvers.
    peak: usize,
}

impl<'a> Carver<'a> {
    /// A carver over real memory; `buf` must start 16-byte aligned.
    pub fn new(buf: &'a mut [u8]) -> Self {
        Carver {
            buf: Some(buf),
            pos: 0,
            peak: 0,
        }
    }

    /// A carver over `arena` from its first 16-byte aligned byte: a
    /// caller's arena need not be aligned, since the byte counts the runtime
    /// reports include [`ALIGN`] of slack. `needed` is that count, for the
    /// error if nothing is left.
    pub fn aligned(arena: &'a mut [u8], needed: usize) -> Result<Self, Error> {
        let got = arena.len();
        let skip = arena.as_ptr().align_offset(ALIGN).min(ALIGN);
        arena
            .get_mut(skip..)
            .map(Carver::new)
            .ok_or(Error::ArenaTooSmall { needed, got })
    }

    /// A carver that only counts (every buffer it returns is empty).
    pub fn counting() -> Self {
        Carver {
            buf: None,
            pos: 0,
            peak: 0,
        }
    }

    /// Whether buffers are real.
    pub fn is_real(&self) -> bool {
        self.buf.is_some()
    }

    /// Bytes used so far from the arena start.
    pub fn used(&self) -> usize {
        self.pos
    }

    /// Highest offset reached so far, sub-carvers included after [`Carver::join`].
    pub fn peak(&self) -> usize {
        self.peak.max(self.pos)
    }

    /// Takes `n` values of `T` (zeroed for real memory).
    pub fn take<T: Pod>(&mut self, n: usize) -> Result<&'a mut [T], Error> {
        let bytes = n
            .checked_mul(core::mem::size_of::<T>())
            .ok_or(Error::TooManyPoints { got: n })?;
        let padded = bytes
            .div_ceil(ALIGN)
            .checked_mul(ALIGN)
            .ok_or(Error::TooManyPoints { got: n })?;
        let start = self.pos;
        self.pos = start
            .checked_add(padded)
            .ok_or(Error::TooManyPoints { got: n })?;
        self.peak = self.peak.max(self.pos);
        match self.buf.take() {
            None => Ok(Default::default()),
            Some(buf) => {
                if buf.len() < padded {
                    let got = start + buf.len();
                    self.buf = Some(buf);
                    return Err(Error::ArenaTooSmall {
                        needed: self.pos,
                        got,
                    });
                }
                let (head, tail) = buf.split_at_mut(padded);
                self.buf = Some(tail);
                let head = &mut head[..bytes];
                head.fill(0);
                bytemuck::try_cast_slice_mut(head).map_err(|_| Error::ArenaTooSmall {
                    needed: self.pos,
                    got: start,
                })
            }
        }
    }

    /// A carver over the remaining memory, for buffers that die before the
    /// next phase. Call [`Carver::join`] with its peak when it is dropped.
    pub fn sub(&mut self) -> Carver<'_> {
        Carver {
            buf: self.buf.as_deref_mut(),
            pos: self.pos,
            peak: self.pos,
        }
    }

    /// The memory not carved yet (empty for a counting carver), for a
    /// caller that hands it on whole.
    pub fn into_rest(self) -> &'a mut [u8] {
        self.buf.unwrap_or_default()
    }

    /// Records the peak of a finished sub-carver.
    pub fn join(&mut self, sub_peak: usize) {
        self.peak = self.peak.max(sub_peak);
    }
}
