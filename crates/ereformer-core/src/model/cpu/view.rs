//! Strided views of row-major f32 matrices: [`Mat`] to read an operand, [`BlockMut`] for the
//! block of an output that one task writes.
//!
//! Parallel products split C into tiles of some rows × some columns. The rows of a tile are
//! not contiguous: between them lie other tiles' columns, written by other tasks at the same
//! time. A `&mut [f32]` spanning a tile's rows would cover those columns too, and two live
//! `&mut` over the same floats are undefined behaviour even when nobody writes the shared
//! part. A [`BlockMut`] instead holds a raw pointer and the block's shape, and only ever makes
//! `&mut` slices of one row's own `cols` values, so the references the tasks hold are
//! disjoint.

use std::marker::PhantomData;

/// What a product does with the block of C it writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accumulate {
    /// `C = A·B`: the old values are never read.
    Overwrite,
    /// `C += A·B`.
    Add,
}

impl Accumulate {
    pub fn adds(self) -> bool {
        self == Self::Add
    }
}

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major with row stride `rs`.
    pub fn rm(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    /// The transpose of a row-major `[cols, rows]` matrix with row stride `rs`.
    pub fn tr(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: 1,
            cs: rs,
        }
    }

    /// Panics unless every element of the view lies inside `data`.
    pub(super) fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
            assert!(last < self.data.len(), "matrix view out of bounds");
        }
    }
}

/// `rows` rows of `cols` writable floats, row stride `ld`, owned by this handle for `'a`: the
/// floats between one row's end and the next row's start are not part of it.
#[derive(Debug)]
pub struct BlockMut<'a> {
    ptr: *mut f32,
    rows: usize,
    cols: usize,
    ld: usize,
    _owns: PhantomData<&'a mut f32>,
}

impl<'a> BlockMut<'a> {
    /// The block of `rows × cols` at the start of `data` (row stride `ld`).
    ///
    /// # Panics
    /// When the block does not fit in `data`, or `cols > ld` with more than one row.
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, ld: usize) -> Self {
        assert!(
            rows <= 1 || cols <= ld,
            "{cols} columns at a row stride of {ld}"
        );
        if rows > 0 && cols > 0 {
            assert!(
                (rows - 1) * ld + cols <= data.len(),
                "a {rows} × {cols} block at stride {ld} in {} floats",
                data.len()
            );
        }
        // SAFETY: the block lies inside `data` (checked), which is borrowed mutably for `'a`;
        // its rows do not overlap since `cols ≤ ld`.
        unsafe { Self::from_raw(data.as_mut_ptr(), rows, cols, ld) }
    }

    /// The block at `ptr`.
    ///
    /// # Safety
    /// For `'a`, the `cols` floats at `ptr + r·ld` for every `r < rows` must be valid for reads
    /// and writes and accessed through nothing but this handle (and what is made from it), and
    /// `cols ≤ ld` when `rows > 1`.
    pub unsafe fn from_raw(ptr: *mut f32, rows: usize, cols: usize, ld: usize) -> Self {
        debug_assert!(rows <= 1 || cols <= ld);
        Self {
            ptr,
            rows,
            cols,
            ld,
            _owns: PhantomData,
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The row stride.
    pub fn ld(&self) -> usize {
        self.ld
    }

    /// Row `r`'s `cols` floats.
    pub fn row(&mut self, r: usize) -> &mut [f32] {
        assert!(r < self.rows, "row {r} of a {}-row block", self.rows);
        // SAFETY: row `r` of the block is valid and owned by this handle (`from_raw`), and the
        // slice borrows the handle mutably, so no other slice of it is live meanwhile.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(r * self.ld), self.cols) }
    }

    /// The first float, for kernels that write the block through raw pointers: they may write
    /// exactly the block's elements, while this handle is borrowed.
    pub fn as_mut_ptr(&mut self) -> *mut f32 {
        self.ptr
    }

    /// The same block, borrowed for a shorter time.
    pub fn reborrow(&mut self) -> BlockMut<'_> {
        // SAFETY: the new handle covers this block and borrows this one mutably for its life.
        unsafe { BlockMut::from_raw(self.ptr, self.rows, self.cols, self.ld) }
    }

    /// Rows `r0 .. r0 + rows` of the block.
    pub fn sub_rows(self, r0: usize, rows: usize) -> BlockMut<'a> {
        assert!(
            r0 + rows <= self.rows,
            "rows {r0}..{} of {}",
            r0 + rows,
            self.rows
        );
        // SAFETY: a part of the block, which this handle gave up (taken by value).
        unsafe {
            BlockMut::from_raw(
                self.ptr.wrapping_add(r0 * self.ld),
                rows,
                self.cols,
                self.ld,
            )
        }
    }

    /// The columns before `at` and those from `at` on, as two blocks.
    pub fn split_cols(self, at: usize) -> (BlockMut<'a>, BlockMut<'a>) {
        assert!(at <= self.cols, "split at column {at} of {}", self.cols);
        let (rows, ld) = (self.rows, self.ld);
        // SAFETY: two disjoint parts of the block, which this handle gave up.
        unsafe {
            (
                BlockMut::from_raw(self.ptr, rows, at, ld),
                BlockMut::from_raw(self.ptr.wrapping_add(at), rows, self.cols - at, ld),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_write_only_their_own_columns() {
        let mut c = vec![0.0f32; 4 * 10];
        let block = BlockMut::new(&mut c[3..], 3, 4, 10);
        let (mut left, mut right) = block.split_cols(1);
        for r in 0..left.rows() {
            left.row(r)[0] = 1.0;
            right.row(r).fill(2.0);
        }
        let mut lower = BlockMut::new(&mut c, 4, 2, 10).sub_rows(3, 1);
        lower.reborrow().row(0).fill(5.0);
        let want: Vec<f32> = (0..40)
            .map(|i| match (i / 10, i % 10) {
                (3, 0 | 1) => 5.0,
                (0..=2, 3) => 1.0,
                (0..=2, 4..=6) => 2.0,
                _ => 0.0,
            })
            .collect();
        assert_eq!(c, want);
    }

    #[test]
    #[should_panic(expected = "block at stride")]
    fn a_block_past_its_buffer_is_refused() {
        let mut c = vec![0.0f32; 25];
        BlockMut::new(&mut c, 3, 6, 10);
    }
}
