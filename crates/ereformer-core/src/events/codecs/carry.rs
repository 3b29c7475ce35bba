//! Splitting a payload fed in arbitrary slices into fixed-size words, carrying a partial word
//! from one `feed` call to the next (shared by every payload decoder).

#[derive(Debug, Clone, Copy)]
pub(crate) struct Carry<const N: usize> {
    buf: [u8; N],
    len: usize,
    /// Bytes of the current message fed so far (for error positions).
    fed: usize,
}

impl<const N: usize> Default for Carry<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
            fed: 0,
        }
    }
}

impl<const N: usize> Carry<N> {
    /// Calls `f(word, byte_position_in_message)` for every complete word of `bytes`: first the
    /// word carried from the previous call, if this completes it; the incomplete tail is kept
    /// for the next call.
    #[inline(always)]
    pub fn words<E>(
        &mut self,
        bytes: &[u8],
        mut f: impl FnMut([u8; N], usize) -> Result<(), E>,
    ) -> Result<(), E> {
        let before = self.fed;
        self.fed += bytes.len();
        let mut rest = bytes;
        if self.len > 0 {
            let need = (N - self.len).min(rest.len());
            self.buf[self.len..self.len + need].copy_from_slice(&rest[..need]);
            self.len += need;
            rest = &rest[need..];
            if self.len < N {
                return Ok(());
            }
            self.len = 0;
            f(self.buf, (before + need).saturating_sub(N))?;
        }
        let start = before + (bytes.len() - rest.len());
        let words = rest.chunks_exact(N);
        let tail = words.remainder();
        for (i, w) in words.enumerate() {
            let mut a = [0u8; N];
            a.copy_from_slice(w);
            f(a, start + N * i)?;
        }
        self.buf[..tail.len()].copy_from_slice(tail);
        self.len = tail.len();
        Ok(())
    }

    /// Where no partial word is pending: records `bytes` as fed, keeps its incomplete tail, and
    /// returns the message position of its first byte (the caller decodes its whole words).
    #[inline(always)]
    pub fn take_whole(&mut self, bytes: &[u8]) -> Option<usize> {
        if self.len != 0 {
            return None;
        }
        let before = self.fed;
        self.fed += bytes.len();
        let tail = bytes.chunks_exact(N).remainder();
        self.buf[..tail.len()].copy_from_slice(tail);
        self.len = tail.len();
        Some(before)
    }

    /// Starts a new message: a partial word left over is dropped (formats §8 ignores it).
    pub fn clear(&mut self) {
        self.len = 0;
        self.fed = 0;
    }
}
