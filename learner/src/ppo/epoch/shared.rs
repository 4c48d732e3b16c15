//! The one unsafe part of the update: a network's parameters shared by the data-parallel crew,
//! read by all and written range by range, in phases the crew's meetings keep apart.

use std::marker::PhantomData;
use std::ops::Range;

/// A network's parameters, shared by the crew in phases its meetings keep apart: every thread
/// reads them while it computes (steps 1 and the KL pass), each writes only its own range while
/// it takes Adam's step (3), and nobody touches them while they reduce (2).
pub(crate) struct Phased<'a> {
    ptr: *mut f32,
    len: usize,
    _borrow: PhantomData<&'a mut [f32]>,
}

// SAFETY: the pointer comes from a `&mut [f32]` the struct borrows for its lifetime; access
// across threads follows the phases above, each phase's accesses ordered after the last's by the
// crew's meeting (a release by each member, an acquire by the leader, a release in the next
// hand-out and an acquire by each member).
unsafe impl Send for Phased<'_> {}
unsafe impl Sync for Phased<'_> {}

impl<'a> Phased<'a> {
    pub(crate) fn new(params: &'a mut [f32]) -> Phased<'a> {
        Phased {
            ptr: params.as_mut_ptr(),
            len: params.len(),
            _borrow: PhantomData,
        }
    }

    /// # Safety
    /// Only in a reading phase: no thread writes any of it until the next meeting.
    pub(crate) unsafe fn read(&self) -> &[f32] {
        // SAFETY: valid for `len` floats (borrowed); nobody writes it now (the caller's promise).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    /// # Safety
    /// Only in the writing phase, for the caller's own range: no other thread reads or writes
    /// `range` until the next meeting (the members' ranges do not overlap).
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn range_mut(&self, range: Range<usize>) -> &mut [f32] {
        assert!(range.end <= self.len, "a range of the parameters");
        // SAFETY: in bounds; this range is the caller's alone now (the caller's promise).
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(range.start), range.len()) }
    }
}
