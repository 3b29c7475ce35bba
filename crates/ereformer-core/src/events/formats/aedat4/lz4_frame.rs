//! One LZ4 frame decompressed in a single pass from a byte slice, through liblz4's frame API.
//!
//! `lz4::Decoder` (a `Read` adapter) feeds liblz4 at most 32 KiB of input at a time, so every
//! block of a DV packet (up to 64 KiB compressed) is first copied into liblz4's own staging
//! buffer, and the adapter copies the input once more into its buffer: two copies of every
//! compressed byte, about a third of the decode time of a DV file. Here liblz4 gets the whole
//! compressed packet and writes straight into the output buffer. The context is kept across
//! packets (liblz4 resets it at the end of each frame, and here after a failed one).

use lz4::liblz4::{
    LZ4FDecompressionContext, LZ4F_createDecompressionContext, LZ4F_decompress,
    LZ4F_freeDecompressionContext, LZ4F_getErrorName, LZ4F_isError, LZ4F_resetDecompressionContext,
    LZ4F_VERSION,
};

/// A liblz4 decompression context.
pub struct Lz4FrameDecoder {
    ctx: LZ4FDecompressionContext,
}

impl Lz4FrameDecoder {
    pub fn new() -> Result<Self, String> {
        let mut ctx = LZ4FDecompressionContext(std::ptr::null_mut());
        // SAFETY: liblz4 writes a new context into `ctx` (or leaves it null on failure).
        let code = unsafe { LZ4F_createDecompressionContext(&mut ctx, LZ4F_VERSION) };
        check(code)?;
        if ctx.0.is_null() {
            return Err("liblz4 could not allocate a decompression context".into());
        }
        Ok(Self { ctx })
    }

    /// Decompresses the one frame at the start of `src` into `out` (replacing its content),
    /// growing `out` while output keeps coming; more than `cap` bytes is an error, and so is
    /// a frame that `src` ends inside. Bytes after the frame are ignored.
    pub fn decompress(
        &mut self,
        src: &[u8],
        out: &mut super::PacketBuffer,
        cap: usize,
    ) -> Result<(), String> {
        let res = self.run(src, out, cap);
        if res.is_err() {
            // SAFETY: `ctx` is a live context; resetting drops the half-decoded frame.
            unsafe { LZ4F_resetDecompressionContext(self.ctx) };
        }
        res
    }

    fn run(&mut self, src: &[u8], out: &mut super::PacketBuffer, cap: usize) -> Result<(), String> {
        out.len = 0;
        let mut read = 0usize;
        loop {
            if out.len == out.buf.len() && !out.grow(cap) {
                return Err(format!("decompresses to more than {cap} bytes"));
            }
            let rest_in = src.get(read..).unwrap_or(&[]);
            let dst = out.buf.get_mut(out.len..).unwrap_or(&mut []);
            let mut dst_size = dst.len();
            let mut src_size = rest_in.len();
            // SAFETY: `dst` and `rest_in` are live, non-overlapping slices of the given lengths;
            // liblz4 writes at most `dst_size` bytes to `dst`, reads at most `src_size` bytes of
            // `rest_in`, and stores in both how many it wrote and read. A null options pointer
            // selects the defaults, `stableDst` = 0 among them: liblz4 then keeps the history a
            // linked block needs in its own buffer before returning, never a pointer into `dst`,
            // so `out` may grow (move) between calls.
            let hint = unsafe {
                LZ4F_decompress(
                    self.ctx,
                    dst.as_mut_ptr(),
                    &mut dst_size,
                    rest_in.as_ptr(),
                    &mut src_size,
                    std::ptr::null(),
                )
            };
            check(hint)?;
            // liblz4 never reports more than it was given; `min` keeps that an invariant here.
            out.len += dst_size.min(dst.len());
            read += src_size.min(rest_in.len());
            if hint == 0 {
                return Ok(());
            }
            if read >= src.len() && dst_size == 0 {
                return Err("the LZ4 frame is cut off".into());
            }
            if src_size == 0 && dst_size == 0 {
                return Err("liblz4 made no progress on the LZ4 frame".into());
            }
        }
    }
}

impl Drop for Lz4FrameDecoder {
    fn drop(&mut self) {
        // SAFETY: `ctx` was created by liblz4 and is freed once, here.
        unsafe { LZ4F_freeDecompressionContext(self.ctx) };
    }
}

/// An liblz4 error code as text.
fn check(code: usize) -> Result<(), String> {
    // SAFETY: `LZ4F_isError` and `LZ4F_getErrorName` take any code; the name is a static
    // NUL-terminated string owned by liblz4.
    unsafe {
        if LZ4F_isError(code) == 0 {
            return Ok(());
        }
        let name = std::ffi::CStr::from_ptr(LZ4F_getErrorName(code));
        Err(format!("LZ4: {}", name.to_string_lossy()))
    }
}
