//! A partial word carried between two `feed` calls.

#[derive(Debug, Clone, Copy)]
pub(crate) struct Carry<const N: usize> {
    buf: [u8; N],
    len: usize,
}

impl<const N: usize> Default for Carry<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
        }
    }
}

impl<const N: usize> Carry<N> {
    /// Completes a carried partial word with the head of `bytes`. Returns the word, if complete,
    /// and the bytes not used.
    #[inline]
    pub fn complete<'a>(&mut self, bytes: &'a [u8]) -> (Option<[u8; N]>, &'a [u8]) {
        if self.len == 0 {
            return (None, bytes);
        }
        let need = (N - self.len).min(bytes.len());
        self.buf[self.len..self.len + need].copy_from_slice(&bytes[..need]);
        self.len += need;
        if self.len == N {
            self.len = 0;
            (Some(self.buf), &bytes[need..])
        } else {
            (None, &bytes[need..])
        }
    }

    /// Keeps the tail (shorter than a word) for the next call.
    #[inline]
    pub fn stash(&mut self, tail: &[u8]) {
        let n = tail.len().min(N);
        self.buf[..n].copy_from_slice(&tail[..n]);
        self.len = n;
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }
}
