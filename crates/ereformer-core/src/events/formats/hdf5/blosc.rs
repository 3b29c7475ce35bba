//! Decoder for the Blosc 1 buffer format, the payload of HDF5 filter 32001 (hdf5-blosc), which
//! DSEC's `events.h5` files use for every dataset (zstd codec, bit shuffle).
//!
//! A Blosc buffer is a 16-byte header, a table of block start offsets, then the blocks:
//!
//! | bytes | field                                                                        |
//! |-------|------------------------------------------------------------------------------|
//! | 0     | format version (1 and 2 from c-blosc 1.x; 3 and 4 from c-blosc2's blosc1 API) |
//! | 1     | codec format version                                                         |
//! | 2     | flags: bit 0 byte shuffle, bit 1 stored uncompressed (memcpy), bit 2 bit shuffle, bit 4 blocks not split, bits 5..7 codec (0 BloscLZ, 1 LZ4/LZ4HC, 2 Snappy, 3 zlib, 4 zstd) |
//! | 3     | type size (bytes per element, what the shuffles work on)                     |
//! | 4..8  | nbytes: decoded size (u32 LE)                                                |
//! | 8..12 | blocksize: decoded bytes per block, the last block holds the rest            |
//! | 12..16| cbytes: size of the whole buffer                                             |
//!
//! A memcpy buffer holds the `nbytes` after the header, with no block table. Otherwise block
//! `k` starts at `bstarts[k]` (i32 LE after the header) and holds one compressed stream per
//! split, each prefixed by its compressed length (i32 LE); a split whose length equals its
//! decoded length is stored raw. A full block is split into `typesize` streams (one per byte
//! of the element, after the shuffle grouped them) unless the flags say not to, the type size
//! is over 16, or the block holds fewer than 128 elements; the last, partial block never is.
//! After decoding, the byte shuffle or bit shuffle of each block is undone.
//!
//! Written here rather than taken from a crate: the Blosc crates on crates.io either compile
//! c-blosc from C sources (`blosc-src`, `blosc-rs`), whose decoder trusts the header it reads,
//! or port all of Blosc 2 with their own zstd and LZ4 (`blosc2-pure-rs`, 57k lines). Decoding
//! Blosc 1 needs only the codecs the engine already links (`zstd`, `lz4`, and `flate2`, which
//! the HDF5 reader brings) plus BloscLZ, which is a small LZ77 variant decoded below.
//!
//! Safety against hostile input: every length is checked against the bytes present, the
//! decoded size against the caller's limit (the chunk size the HDF5 layout states), and the
//! output grows one decoded block at a time, so a header that claims gigabytes allocates
//! nothing it cannot fill.

use std::fmt;

/// Bytes of a Blosc 1 header.
const HEADER_LEN: usize = 16;
/// Blocks are split into per-byte streams only up to this type size...
const MAX_SPLITS: usize = 16;
/// ...and when the block holds at least this many elements.
const MIN_SPLIT_ELEMENTS: usize = 128;

const FLAG_SHUFFLE: u8 = 0x01;
const FLAG_MEMCPYED: u8 = 0x02;
const FLAG_BITSHUFFLE: u8 = 0x04;
const FLAG_DONT_SPLIT: u8 = 0x10;

/// Why a buffer cannot be decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BloscError {
    /// A codec or header variant this decoder does not read (Snappy, Blosc 2 extended headers).
    Unsupported(String),
    /// The buffer contradicts itself or its compressed streams are corrupt.
    Corrupt(String),
}

impl fmt::Display for BloscError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BloscError::Unsupported(m) => write!(f, "unsupported Blosc buffer: {m}"),
            BloscError::Corrupt(m) => write!(f, "corrupt Blosc buffer: {m}"),
        }
    }
}

impl std::error::Error for BloscError {}

fn corrupt(msg: impl Into<String>) -> BloscError {
    BloscError::Corrupt(msg.into())
}

fn read_u32(src: &[u8], at: usize) -> Option<u32> {
    let b = src.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// The codec of a buffer, from flag bits 5..7.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    BloscLz,
    Lz4,
    Zlib,
    Zstd,
}

/// The parsed 16-byte header.
#[derive(Debug, Clone, Copy)]
struct Header {
    version: u8,
    flags: u8,
    typesize: usize,
    nbytes: usize,
    blocksize: usize,
    cbytes: usize,
}

fn parse_header(src: &[u8], max_nbytes: usize) -> Result<Header, BloscError> {
    if src.len() < HEADER_LEN {
        return Err(corrupt(format!(
            "{} bytes, shorter than the 16-byte header",
            src.len()
        )));
    }
    let version = src[0];
    let flags = src[2];
    if version == 0 || version > 4 {
        return Err(BloscError::Unsupported(format!("format version {version}")));
    }
    // Blosc 2 marks its 32-byte extended header by setting both shuffle bits, which a Blosc 1
    // buffer never does.
    if flags & (FLAG_SHUFFLE | FLAG_BITSHUFFLE) == FLAG_SHUFFLE | FLAG_BITSHUFFLE {
        return Err(BloscError::Unsupported(
            "Blosc 2 extended header (flags 0x05)".into(),
        ));
    }
    let field = |at| read_u32(src, at).map(|v| v as usize).unwrap_or(0);
    let header = Header {
        version,
        flags,
        typesize: usize::from(src[3]),
        nbytes: field(4),
        blocksize: field(8),
        cbytes: field(12),
    };
    if header.nbytes > max_nbytes {
        return Err(corrupt(format!(
            "decoded size {} is over the {max_nbytes} bytes the chunk can hold",
            header.nbytes
        )));
    }
    if header.cbytes > src.len() || header.cbytes < HEADER_LEN {
        return Err(corrupt(format!(
            "header states {} bytes but the chunk holds {}",
            header.cbytes,
            src.len()
        )));
    }
    if header.typesize == 0 {
        return Err(corrupt("type size 0"));
    }
    if header.nbytes > 0 && header.blocksize == 0 {
        return Err(corrupt("block size 0"));
    }
    Ok(header)
}

/// Decodes one Blosc 1 buffer (as the hdf5-blosc filter stores a chunk). `max_nbytes` is the
/// most the caller accepts: a header stating more is refused before anything is allocated.
pub fn decompress(src: &[u8], max_nbytes: usize) -> Result<Vec<u8>, BloscError> {
    let h = parse_header(src, max_nbytes)?;
    let src = &src[..h.cbytes];
    if h.nbytes == 0 {
        return Ok(Vec::new());
    }
    if h.flags & FLAG_MEMCPYED != 0 {
        let body = src
            .get(HEADER_LEN..HEADER_LEN + h.nbytes)
            .ok_or_else(|| corrupt("stored buffer shorter than its stated size"))?;
        return Ok(body.to_vec());
    }
    let codec = match h.flags >> 5 {
        0 => Codec::BloscLz,
        1 => Codec::Lz4,
        2 => return Err(BloscError::Unsupported("Snappy codec".into())),
        3 => Codec::Zlib,
        4 => Codec::Zstd,
        other => return Err(BloscError::Unsupported(format!("codec {other}"))),
    };
    let blocksize = h.blocksize.min(h.nbytes);
    let nblocks = h.nbytes.div_ceil(blocksize);
    let table_end = nblocks
        .checked_mul(4)
        .and_then(|n| n.checked_add(HEADER_LEN))
        .filter(|&end| end <= src.len())
        .ok_or_else(|| corrupt(format!("block table of {nblocks} blocks is past the end")))?;

    let mut decoder = BlockDecoder::new(codec)?;
    // Grown one block at a time, so only what really decodes is allocated.
    let mut out = Vec::with_capacity(blocksize);
    let mut tmp = vec![0u8; blocksize];
    for k in 0..nblocks {
        let start = HEADER_LEN + 4 * k;
        let bstart = read_u32(src, start).map(|v| v as usize).unwrap_or(0);
        if bstart < table_end || bstart >= src.len() {
            return Err(corrupt(format!(
                "block {k} starts at {bstart}, outside {table_end}..{}",
                src.len()
            )));
        }
        let leftover = k + 1 == nblocks && h.nbytes % blocksize != 0;
        let bsize = if leftover {
            h.nbytes % blocksize
        } else {
            blocksize
        };
        let dont_split = h.flags & FLAG_DONT_SPLIT != 0;
        let nsplits = if !dont_split
            && !leftover
            && h.typesize <= MAX_SPLITS
            && bsize / h.typesize >= MIN_SPLIT_ELEMENTS
        {
            h.typesize
        } else {
            1
        };
        let neblock = bsize / nsplits;
        if neblock * nsplits != bsize {
            return Err(corrupt(format!(
                "block {k} of {bsize} bytes does not split into {nsplits} streams"
            )));
        }
        let block = &mut tmp[..bsize];
        let mut pos = bstart;
        for (j, split) in block.chunks_exact_mut(neblock).enumerate() {
            let clen = read_u32(src, pos)
                .map(|v| v as usize)
                .ok_or_else(|| corrupt(format!("block {k} split {j}: length past the end")))?;
            pos += 4;
            let stream = pos
                .checked_add(clen)
                .and_then(|end| src.get(pos..end))
                .ok_or_else(|| {
                    corrupt(format!(
                        "block {k} split {j}: {clen} compressed bytes past the end"
                    ))
                })?;
            pos += clen;
            if clen == neblock {
                split.copy_from_slice(stream);
            } else {
                decoder
                    .decode(stream, split)
                    .map_err(|e| corrupt(format!("block {k} split {j}: {e}")))?;
            }
        }
        let at = out.len();
        out.resize(at + bsize, 0);
        let dest = &mut out[at..];
        if h.flags & FLAG_SHUFFLE != 0 && h.typesize > 1 {
            unshuffle(h.typesize, block, dest);
        } else if h.flags & FLAG_BITSHUFFLE != 0 {
            bitunshuffle(h.typesize, block, dest, h.version);
        } else {
            dest.copy_from_slice(block);
        }
    }
    Ok(out)
}

thread_local! {
    /// One zstd decompression context a thread: making one costs more than decoding a small
    /// chunk, and DSEC files hold hundreds of thousands of chunks.
    static ZSTD: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

fn zstd_decompress(src: &[u8], dst: &mut [u8]) -> Result<usize, String> {
    ZSTD.with(|cell| {
        let mut slot = cell.borrow_mut();
        let z = match &mut *slot {
            Some(z) => z,
            none => none.insert(zstd::bulk::Decompressor::new().map_err(|e| format!("zstd: {e}"))?),
        };
        z.decompress_to_buffer(src, dst)
            .map_err(|e| format!("zstd: {e}"))
    })
}

/// One codec's decoder.
enum BlockDecoder {
    BloscLz,
    Lz4,
    Zlib,
    Zstd,
}

impl BlockDecoder {
    fn new(codec: Codec) -> Result<Self, BloscError> {
        Ok(match codec {
            Codec::BloscLz => BlockDecoder::BloscLz,
            Codec::Lz4 => BlockDecoder::Lz4,
            Codec::Zlib => BlockDecoder::Zlib,
            Codec::Zstd => BlockDecoder::Zstd,
        })
    }

    /// Decodes `src` into exactly `dst.len()` bytes.
    fn decode(&mut self, src: &[u8], dst: &mut [u8]) -> Result<(), String> {
        let want = dst.len();
        let got = match self {
            BlockDecoder::BloscLz => blosclz_decompress(src, dst)?,
            BlockDecoder::Lz4 => {
                let size = i32::try_from(want).map_err(|_| "LZ4 block over 2 GiB".to_string())?;
                lz4::block::decompress_to_buffer(src, Some(size), dst)
                    .map_err(|e| format!("LZ4: {e}"))?
            }
            BlockDecoder::Zlib => {
                let mut z = flate2::Decompress::new(true);
                let status = z
                    .decompress(src, dst, flate2::FlushDecompress::Finish)
                    .map_err(|e| format!("zlib: {e}"))?;
                if status != flate2::Status::StreamEnd {
                    return Err("zlib stream does not end where the block does".into());
                }
                usize::try_from(z.total_out()).unwrap_or(usize::MAX)
            }
            BlockDecoder::Zstd => zstd_decompress(src, dst)?,
        };
        if got != want {
            return Err(format!("decoded {got} bytes, expected {want}"));
        }
        Ok(())
    }
}

/// BloscLZ, Blosc's own LZ77 codec (a FastLZ variant). Control byte `c`: below 32 a literal
/// run of `c + 1` bytes follows; else a match of `(c >> 5) + 2` bytes (7 in the top bits means
/// more length bytes follow, each added, until one is not 255), at distance
/// `((c & 31) << 8) + next byte + 1`, or, when that is 31 and 255, at a 16-bit distance plus
/// 8192 in the next two bytes (big-endian). The first control byte carries a codec marker in
/// its top three bits, which is masked off.
fn blosclz_decompress(src: &[u8], dst: &mut [u8]) -> Result<usize, String> {
    const MAX_DISTANCE: usize = 8191;
    let err = |what: &str| Err(format!("BloscLZ: {what}"));
    let Some((&first, mut rest)) = src.split_first() else {
        return Ok(0);
    };
    let mut ctrl = usize::from(first & 31);
    let mut op = 0usize;
    loop {
        if ctrl >= 32 {
            let mut len = (ctrl >> 5) - 1;
            let ofs = (ctrl & 31) << 8;
            if len == 6 {
                loop {
                    let Some((&code, r)) = rest.split_first() else {
                        return err("match length past the end");
                    };
                    rest = r;
                    len += usize::from(code);
                    if code != 255 {
                        break;
                    }
                }
            }
            let Some((&code, r)) = rest.split_first() else {
                return err("match distance past the end");
            };
            rest = r;
            let mut distance = ofs + usize::from(code) + 1;
            if code == 255 && ofs == 31 << 8 {
                let [hi, lo, r @ ..] = rest else {
                    return err("far match distance past the end");
                };
                rest = r;
                distance = ((usize::from(*hi) << 8) | usize::from(*lo)) + MAX_DISTANCE + 1;
            }
            let len = len + 3;
            if distance > op {
                return err("match reaches before the block");
            }
            if op + len > dst.len() {
                return err("match runs past the block");
            }
            // The source may overlap what is being written (a run), so copy forwards.
            let from = op - distance;
            if distance >= len {
                dst.copy_within(from..from + len, op);
            } else {
                for i in 0..len {
                    dst[op + i] = dst[from + i];
                }
            }
            op += len;
        } else {
            let n = ctrl + 1;
            if op + n > dst.len() {
                return err("literal run past the block");
            }
            let Some(lit) = rest.get(..n) else {
                return err("literal run past the end");
            };
            dst[op..op + n].copy_from_slice(lit);
            rest = &rest[n..];
            op += n;
        }
        match rest.split_first() {
            Some((&c, r)) => {
                ctrl = usize::from(c);
                rest = r;
            }
            None => return Ok(op),
        }
    }
}

/// Undoes the byte shuffle: the encoder wrote byte `j` of every element as plane `j`.
/// Bytes past the last whole element were left in place.
fn unshuffle(typesize: usize, src: &[u8], dst: &mut [u8]) {
    let n = src.len() / typesize;
    let whole = n * typesize;
    match typesize {
        // The common widths get loops the compiler unrolls; the same rule as the general arm.
        2 => unshuffle_fixed::<2>(src, dst, n),
        4 => unshuffle_fixed::<4>(src, dst, n),
        8 => unshuffle_fixed::<8>(src, dst, n),
        _ => {
            for (j, plane) in src[..whole].chunks_exact(n.max(1)).enumerate() {
                for (i, &b) in plane.iter().enumerate().take(n) {
                    dst[i * typesize + j] = b;
                }
            }
        }
    }
    dst[whole..].copy_from_slice(&src[whole..]);
}

fn unshuffle_fixed<const T: usize>(src: &[u8], dst: &mut [u8], n: usize) {
    let planes: [&[u8]; T] = std::array::from_fn(|j| &src[j * n..(j + 1) * n]);
    for (i, element) in dst[..n * T].chunks_exact_mut(T).enumerate() {
        for j in 0..T {
            element[j] = planes[j][i];
        }
    }
}

/// Undoes the bit shuffle (the bitshuffle library's transposition): for `size` elements of
/// `typesize` bytes, bit plane `b = 8 * byte + bit` holds bit `bit` of byte `byte` of every
/// element, element `i` at bit `i % 8` of byte `i / 8` of the plane. Only a multiple of 8
/// elements is transposed; the bytes after them are stored as they were. Format version 2
/// transposed nothing at all when the count was not a multiple of 8.
fn bitunshuffle(typesize: usize, src: &[u8], dst: &mut [u8], version: u8) {
    let size = src.len() / typesize;
    let transposed = if version == 2 {
        if size.is_multiple_of(8) {
            size
        } else {
            0
        }
    } else {
        size - size % 8
    };
    let groups = transposed / 8;
    match typesize {
        // DSEC's widths (u8 p, u16 x and y, u32 t, u64 ms_to_idx) get loops unrolled over
        // the element's bytes; the same rule as the general arm.
        1 => bitunshuffle_fixed::<1>(src, dst, groups),
        2 => bitunshuffle_fixed::<2>(src, dst, groups),
        4 => bitunshuffle_fixed::<4>(src, dst, groups),
        8 => bitunshuffle_fixed::<8>(src, dst, groups),
        _ => {
            let plane_len = groups; // bytes per bit plane
            for byte in 0..typesize {
                let planes = &src[byte * 8 * plane_len..(byte + 1) * 8 * plane_len];
                for g in 0..groups {
                    // Gather bit `kk` of the 8 elements of group `g` as byte `kk`, transpose
                    // the 8x8 bit matrix, and byte `m` is byte `byte` of element `8g + m`.
                    let mut x = 0u64;
                    for kk in 0..8 {
                        x |= u64::from(planes[kk * plane_len + g]) << (8 * kk);
                    }
                    let x = transpose8x8(x);
                    for m in 0..8 {
                        dst[(8 * g + m) * typesize + byte] = (x >> (8 * m)) as u8;
                    }
                }
            }
        }
    }
    let done = transposed * typesize;
    dst[done..].copy_from_slice(&src[done..]);
}

/// [`bitunshuffle`] for `T`-byte elements: group by group (8 elements), each of the element's
/// bytes gathered from its 8 bit planes and transposed.
fn bitunshuffle_fixed<const T: usize>(src: &[u8], dst: &mut [u8], groups: usize) {
    let rows: [[&[u8]; 8]; T] = std::array::from_fn(|byte| {
        std::array::from_fn(|kk| {
            let at = (byte * 8 + kk) * groups;
            &src[at..at + groups]
        })
    });
    let dst = &mut dst[..groups * 8 * T];
    for g in 0..groups {
        // Every row holds `groups` bytes and `g < groups`: the compiler drops the checks.
        let out = &mut dst[g * 8 * T..(g + 1) * 8 * T];
        for (byte, planes) in rows.iter().enumerate() {
            let x = u64::from_le_bytes([
                planes[0][g],
                planes[1][g],
                planes[2][g],
                planes[3][g],
                planes[4][g],
                planes[5][g],
                planes[6][g],
                planes[7][g],
            ]);
            let x = transpose8x8(x);
            for m in 0..8 {
                out[m * T + byte] = (x >> (8 * m)) as u8;
            }
        }
    }
}

/// Transposes the 8x8 bit matrix whose row `r` is byte `r` (bit `c` = column `c`).
#[inline]
fn transpose8x8(mut x: u64) -> u64 {
    let t = (x ^ (x >> 7)) & 0x00AA_00AA_00AA_00AA;
    x = x ^ t ^ (t << 7);
    let t = (x ^ (x >> 14)) & 0x0000_CCCC_0000_CCCC;
    x = x ^ t ^ (t << 14);
    let t = (x ^ (x >> 28)) & 0x0000_0000_F0F0_F0F0;
    x ^ t ^ (t << 28)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn transpose_matches_the_naive_rule() {
        let x = 0x0123_4567_89ab_cdefu64;
        let t = transpose8x8(x);
        for r in 0..8 {
            for c in 0..8 {
                assert_eq!((x >> (8 * r + c)) & 1, (t >> (8 * c + r)) & 1);
            }
        }
    }

    /// The bit shuffle as its definition states it, for checking the fast inverse.
    fn bitshuffle_naive(typesize: usize, src: &[u8]) -> Vec<u8> {
        let size = src.len() / typesize;
        let n8 = size - size % 8;
        let mut out = vec![0u8; src.len()];
        for i in 0..n8 {
            for b in 0..typesize * 8 {
                let bit = (src[i * typesize + b / 8] >> (b % 8)) & 1;
                out[b * n8 / 8 + i / 8] |= bit << (i % 8);
            }
        }
        out[n8 * typesize..].copy_from_slice(&src[n8 * typesize..]);
        out
    }

    fn shuffle_naive(typesize: usize, src: &[u8]) -> Vec<u8> {
        let n = src.len() / typesize;
        let mut out = src.to_vec();
        for i in 0..n {
            for j in 0..typesize {
                out[j * n + i] = src[i * typesize + j];
            }
        }
        out
    }

    proptest! {
        #[test]
        fn bitunshuffle_inverts_bitshuffle(typesize in 1usize..9, data in proptest::collection::vec(any::<u8>(), 0..600)) {
            let shuffled = bitshuffle_naive(typesize, &data);
            let mut back = vec![0u8; data.len()];
            bitunshuffle(typesize, &shuffled, &mut back, 3);
            prop_assert_eq!(back, data);
        }

        #[test]
        fn unshuffle_inverts_shuffle(typesize in 1usize..17, data in proptest::collection::vec(any::<u8>(), 0..600)) {
            let shuffled = shuffle_naive(typesize, &data);
            let mut back = vec![0u8; data.len()];
            unshuffle(typesize, &shuffled, &mut back);
            prop_assert_eq!(back, data);
        }

        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decompress(&data, 1 << 16);
        }

        #[test]
        fn arbitrary_blosclz_never_panics(data in proptest::collection::vec(any::<u8>(), 0..200), n in 0usize..600) {
            let mut out = vec![0u8; n];
            let _ = blosclz_decompress(&data, &mut out);
        }
    }

    include!("blosc_vectors.rs");

    /// The decoded bytes of each vector in `blosc_vectors.rs`.
    fn vector_data(name: &str) -> Vec<u8> {
        if name == "blosclz_random" {
            let mut x: u32 = 0x9E37_79B9;
            return (0..600)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    x as u8
                })
                .collect();
        }
        if name.contains("multiblock") {
            return (0..40_000u32)
                .flat_map(|i| (i / 64).to_le_bytes())
                .collect();
        }
        let mut data: Vec<u8> = (0..750u64)
            .flat_map(|i| {
                let jump = if (i * 2_654_435_761) % 5 == 0 {
                    i % 251
                } else {
                    0
                };
                ((i / 7 + jump) as u32).to_le_bytes()
            })
            .collect();
        if name == "zstd_typesize2_odd" {
            data.truncate(2999);
        }
        data
    }

    fn unhex(s: &str) -> Vec<u8> {
        (0..s.len() / 2)
            .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap())
            .collect()
    }

    #[test]
    fn c_blosc_buffers_decode_exactly() {
        for &(name, len, hex) in VECTORS {
            let buf = unhex(hex);
            let expected = vector_data(name);
            assert_eq!(expected.len(), len, "{name}");
            let got = decompress(&buf, len).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(got == expected, "{name}: decoded bytes differ");
            // One byte less of limit, or of buffer, is refused rather than misread.
            assert!(decompress(&buf, len - 1).is_err(), "{name}");
            assert!(decompress(&buf[..buf.len() - 1], len).is_err(), "{name}");
        }
    }

    #[test]
    fn corrupted_c_blosc_buffers_never_panic() {
        for &(name, len, hex) in VECTORS {
            let buf = unhex(hex);
            for at in (0..buf.len()).step_by(7) {
                let mut b = buf.clone();
                b[at] ^= 0x5a;
                if let Ok(out) = decompress(&b, len) {
                    assert_eq!(out.len(), len, "{name} byte {at}");
                }
            }
        }
    }

    #[test]
    fn a_header_claiming_more_than_the_limit_is_refused() {
        let mut buf = vec![2u8, 1, 0x02, 1];
        buf.extend_from_slice(&(1u32 << 30).to_le_bytes());
        buf.extend_from_slice(&(1u32 << 30).to_le_bytes());
        buf.extend_from_slice(&16u32.to_le_bytes());
        assert!(matches!(
            decompress(&buf, 1 << 20),
            Err(BloscError::Corrupt(_))
        ));
    }
}
