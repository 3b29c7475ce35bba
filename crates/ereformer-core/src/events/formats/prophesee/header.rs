//! The `%` text header of Prophesee RAW and DAT files.
//!
//! A header is a run of lines that begin with `%`: `% key value`. New-style headers (Metavision
//! 2 and later) end with the line `% end`; old-style ones (older RAW files, every DAT file) have
//! no end line, and the data start at the first byte that does not begin a `%` line. A data word
//! whose first byte happens to be `%` (0x25) would look like one more header line; a header line
//! is text, so a "line" holding control bytes or invalid UTF-8 is taken as the start of the data
//! instead (the binary words after 0x25 almost never form 100 % printable text up to a newline).
//!
//! The header's length is capped at [`MAX_HEADER_BYTES`]: a file of endless `%` lines is an
//! error, not an unbounded allocation.

use std::io::Read;
use std::path::Path;

use super::source::ByteSource;
use crate::events::error::EventsError;

/// The most header bytes read before giving up (real headers are a few hundred bytes).
pub const MAX_HEADER_BYTES: u64 = 1 << 20;

/// The RAW encodings read here, as listed in errors.
pub const SUPPORTED_RAW_ENCODINGS: &str = "EVT 2.0 (`% format EVT2` / `% evt 2.0`), EVT 2.1 \
(`EVT21`, `EVT21;endianness=legacy` / `% evt 2.1`), EVT 3.0 (`EVT3` / `% evt 3.0`)";

/// A parsed `%` header.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Header {
    /// `(key, value)` per line in file order: the key is the first word after `%`, the value
    /// the rest of the line, trimmed (`% format EVT3;height=480;width=640` gives `format` and
    /// `EVT3;height=480;width=640`). The `% end` line is not listed.
    pub entries: Vec<(String, String)>,
    /// File offset of each entry's line (for error messages).
    pub line_offsets: Vec<u64>,
    /// File offset of the first byte after the header.
    pub data_offset: u64,
    /// Whether the header ended with a `% end` line (new style).
    pub has_end_line: bool,
}

impl Header {
    /// The value of the first line with this key (ASCII case-insensitive: RAW files write
    /// `date`, older ones `Date`).
    pub fn get(&self, key: &str) -> Option<&str> {
        self.get_at(key).map(|(v, _)| v)
    }

    /// The value and the file offset of its line.
    pub fn get_at(&self, key: &str) -> Option<(&str, u64)> {
        self.entries
            .iter()
            .zip(&self.line_offsets)
            .find(|((k, _), _)| k.eq_ignore_ascii_case(key))
            .map(|((_, v), off)| (v.as_str(), *off))
    }
}

/// What the bytes at the current position are.
enum Scan<'a> {
    /// A header line: its text after `%` (no newline or `\r`), and its length with the newline.
    Line { text: &'a str, len: usize },
    /// The bytes do not begin a header line: the data start here.
    End,
    /// The line's newline has not been read yet.
    Incomplete,
}

fn is_text(line: &[u8]) -> Option<&str> {
    let s = std::str::from_utf8(line).ok()?;
    (!s.chars().any(|c| c.is_control() && c != '\t')).then_some(s)
}

fn scan_line(bytes: &[u8], eof: bool) -> Scan<'_> {
    match bytes.first() {
        None if eof => return Scan::End,
        None => return Scan::Incomplete,
        Some(&b) if b != b'%' => return Scan::End,
        Some(_) => {}
    }
    let (body, len) = match bytes.iter().position(|&b| b == b'\n') {
        Some(i) => (bytes.get(1..i).unwrap_or(&[]), i + 1),
        None => {
            let rest = bytes.get(1..).unwrap_or(&[]);
            if !eof {
                // Binary bytes already seen settle it without reading further.
                let valid = match std::str::from_utf8(rest) {
                    Ok(_) => rest,
                    // A UTF-8 sequence may be cut by the end of the read.
                    Err(e) if e.error_len().is_none() => rest.get(..e.valid_up_to()).unwrap_or(&[]),
                    Err(_) => return Scan::End,
                };
                return match is_text(valid) {
                    Some(_) => Scan::Incomplete,
                    None => Scan::End,
                };
            }
            (rest, bytes.len())
        }
    };
    let body = body.strip_suffix(b"\r").unwrap_or(body);
    match is_text(body) {
        Some(text) => Scan::Line { text, len },
        None => Scan::End,
    }
}

/// `% key value` → (`key`, `value`).
fn split_line(text: &str) -> (&str, &str) {
    let t = text.trim();
    match t.split_once(char::is_whitespace) {
        Some((k, v)) => (k, v.trim()),
        None => (t, ""),
    }
}

fn header_error(
    file: &Path,
    format: &'static str,
    kind: &'static str,
    offset: u64,
    message: String,
) -> EventsError {
    EventsError::Format {
        file: file.to_path_buf(),
        format,
        kind,
        offset,
        message,
    }
}

/// Reads the header from the start of `src`, leaving `src` at the first data byte.
pub(crate) fn read_header<R: Read>(
    src: &mut ByteSource<R>,
    file: &Path,
    format: &'static str,
) -> Result<Header, EventsError> {
    let start = src.pos();
    let mut header = Header::default();
    loop {
        let line_offset = src.pos();
        let (entry, len) = match scan_line(src.available(), src.at_eof()) {
            Scan::Incomplete => {
                if src.is_full() || line_offset - start > MAX_HEADER_BYTES {
                    return Err(header_error(
                        file,
                        format,
                        "header_too_long",
                        line_offset,
                        format!(
                            "the `%` header line at offset {line_offset} runs past the \
                             {MAX_HEADER_BYTES}-byte header limit without a newline"
                        ),
                    ));
                }
                src.fill()?;
                continue;
            }
            Scan::End => break,
            Scan::Line { text, len } => {
                let (k, v) = split_line(text);
                ((k.to_string(), v.to_string()), len)
            }
        };
        if line_offset - start + len as u64 > MAX_HEADER_BYTES {
            return Err(header_error(
                file,
                format,
                "header_too_long",
                line_offset,
                format!(
                    "the `%` header runs past {MAX_HEADER_BYTES} bytes (line at offset \
                     {line_offset}); a real header is a few hundred bytes"
                ),
            ));
        }
        src.consume(len);
        if entry.0.eq_ignore_ascii_case("end") && entry.1.is_empty() {
            header.has_end_line = true;
            break;
        }
        if !entry.0.is_empty() {
            header.entries.push(entry);
            header.line_offsets.push(line_offset);
        }
    }
    header.data_offset = src.pos();
    Ok(header)
}

/// A RAW file's word encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawEncoding {
    /// EVT 2.0: 32-bit words.
    Evt2,
    /// EVT 2.1: 64-bit words. `legacy`: the two 32-bit halves are swapped (the word's upper
    /// half, with the type, comes first), as IMX636 and Gen4.1 sensors send it and Metavision
    /// marks with `endianness=legacy` in `% format`.
    Evt21 { legacy: bool },
    /// EVT 3.0: 16-bit words.
    Evt3,
}

impl RawEncoding {
    /// The name in [`StreamDescription::encoding`](super::super::StreamDescription).
    pub fn name(self) -> &'static str {
        match self {
            RawEncoding::Evt2 => "evt2",
            RawEncoding::Evt21 { .. } => "evt21",
            RawEncoding::Evt3 => "evt3",
        }
    }

    /// Bytes per word.
    pub fn word_bytes(self) -> usize {
        match self {
            RawEncoding::Evt2 => 4,
            RawEncoding::Evt21 { .. } => 8,
            RawEncoding::Evt3 => 2,
        }
    }
}

/// What a RAW header states about the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawLayout {
    pub encoding: RawEncoding,
    pub width: Option<u32>,
    pub height: Option<u32>,
}

fn parse_dim(
    s: &str,
    what: &str,
    file: &Path,
    format: &'static str,
    offset: u64,
) -> Result<u32, EventsError> {
    match s.trim().parse::<u32>() {
        Ok(v) if v > 0 => Ok(v),
        _ => Err(header_error(
            file,
            format,
            "bad_header",
            offset,
            format!("header line at offset {offset}: {what} {s:?} is not a positive integer"),
        )),
    }
}

/// `640x480` → (640, 480).
fn parse_geometry(
    s: &str,
    file: &Path,
    format: &'static str,
    offset: u64,
) -> Result<(u32, u32), EventsError> {
    match s.split_once(['x', 'X']) {
        Some((w, h)) => Ok((
            parse_dim(w, "geometry width", file, format, offset)?,
            parse_dim(h, "geometry height", file, format, offset)?,
        )),
        None => Err(header_error(
            file,
            format,
            "bad_header",
            offset,
            format!("header line at offset {offset}: geometry {s:?} is not WIDTHxHEIGHT"),
        )),
    }
}

fn unsupported(file: &Path, offset: u64, what: String) -> EventsError {
    header_error(
        file,
        "prophesee_raw",
        "unsupported_encoding",
        offset,
        format!("{what} is not supported; supported: {SUPPORTED_RAW_ENCODINGS}"),
    )
}

/// The encoding and sensor size of a RAW file: `% format ENC;height=H;width=W` wins over
/// `% evt X.Y` for the encoding and over `% geometry WxH` for the size.
pub(crate) fn raw_layout(header: &Header, file: &Path) -> Result<RawLayout, EventsError> {
    const FMT: &str = "prophesee_raw";
    let mut encoding = None;
    let mut size = None;
    if let Some((value, off)) = header.get_at("format") {
        let mut parts = value.split(';');
        let name = parts.next().unwrap_or("").trim();
        let (mut w, mut h, mut endianness) = (None, None, None);
        for p in parts {
            let (k, v) = p.split_once('=').unwrap_or((p, ""));
            match k.trim().to_ascii_lowercase().as_str() {
                "width" => w = Some(parse_dim(v, "format width", file, FMT, off)?),
                "height" => h = Some(parse_dim(v, "format height", file, FMT, off)?),
                "endianness" => endianness = Some(v.trim().to_ascii_lowercase()),
                _ => {}
            }
        }
        if let (Some(w), Some(h)) = (w, h) {
            size = Some((w, h));
        }
        let legacy = match endianness.as_deref() {
            None | Some("little") => false,
            Some("legacy") => true,
            Some(other) => {
                return Err(unsupported(
                    file,
                    off,
                    format!("`% format {value}` (endianness {other:?})"),
                ))
            }
        };
        encoding = Some(match name.to_ascii_uppercase().as_str() {
            "EVT2" => RawEncoding::Evt2,
            "EVT21" => RawEncoding::Evt21 { legacy },
            "EVT3" => RawEncoding::Evt3,
            _ => {
                return Err(unsupported(
                    file,
                    off,
                    format!("encoding {name:?} (`% format {value}`)"),
                ))
            }
        });
    }
    if encoding.is_none() {
        if let Some((value, off)) = header.get_at("evt") {
            encoding = Some(match value {
                "2.0" | "2" => RawEncoding::Evt2,
                "2.1" => RawEncoding::Evt21 { legacy: false },
                "3.0" | "3" => RawEncoding::Evt3,
                _ => {
                    return Err(unsupported(
                        file,
                        off,
                        format!("EVT version {value:?} (`% evt {value}`)"),
                    ))
                }
            });
        }
    }
    let encoding = encoding.ok_or_else(|| {
        unsupported(
            file,
            0,
            "a RAW header that states no encoding (no `% format` or `% evt` line)".to_string(),
        )
    })?;
    if size.is_none() {
        if let Some((value, off)) = header.get_at("geometry") {
            size = Some(parse_geometry(value, file, FMT, off)?);
        }
    }
    Ok(RawLayout {
        encoding,
        width: size.map(|s| s.0),
        height: size.map(|s| s.1),
    })
}

/// The record layout of a DAT file, from `% Version`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatVersion {
    /// x in bits 0..8, y in bits 9..16, polarity in bits 17..20 of the record's second u32.
    V1,
    /// x in bits 0..13, y in bits 14..27, polarity in bits 28..31 (the layout Metavision writes).
    V2,
}

/// What a DAT header states: record layout and sensor size (`% Width`, `% Height`, or
/// `% geometry WxH`).
pub(crate) fn dat_layout(
    header: &Header,
    file: &Path,
) -> Result<(DatVersion, Option<(u32, u32)>), EventsError> {
    const FMT: &str = "prophesee_dat";
    let version = match header.get_at("version") {
        None => DatVersion::V2,
        Some(("1", _)) => DatVersion::V1,
        Some(("2", _)) => DatVersion::V2,
        Some((v, off)) => {
            return Err(header_error(
                file,
                FMT,
                "unsupported_encoding",
                off,
                format!("DAT `% Version {v}` is not supported; supported: 1, 2"),
            ))
        }
    };
    let size = match (header.get_at("width"), header.get_at("height")) {
        (Some((w, wo)), Some((h, ho))) => Some((
            parse_dim(w, "Width", file, FMT, wo)?,
            parse_dim(h, "Height", file, FMT, ho)?,
        )),
        _ => match header.get_at("geometry") {
            Some((g, off)) => Some(parse_geometry(g, file, FMT, off)?),
            None => None,
        },
    };
    Ok((version, size))
}

/// Which Prophesee file the first bytes of a file begin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PropheseeFile {
    /// A RAW file (EVT 2.0, 2.1 or 3.0 words after the header).
    Raw,
    /// A DAT file (8-byte CD records after the header).
    Dat,
}

/// Tells a RAW file from a DAT file from its first bytes (a few KiB are plenty; a header cut by
/// the end of `head` is judged on its complete lines). `None`: not a Prophesee header, or one
/// too terse to tell.
///
/// A line `% evt …` or `% format …` means RAW; `% Data file containing …`, `% Version`, `% Width`
/// or `% Height` mean DAT; otherwise the keys Metavision writes in RAW headers (`% geometry`,
/// `% plugin_name`, `% serial_number`, `% integrator_name`, …) mean RAW.
pub fn sniff(head: &[u8]) -> Option<PropheseeFile> {
    let mut rest = head;
    let mut keys: Vec<String> = Vec::new();
    let mut first_line: Option<String> = None;
    while let Scan::Line { text, len } = scan_line(rest, false) {
        let (k, _) = split_line(text);
        if first_line.is_none() {
            first_line = Some(text.trim().to_string());
        }
        if k.eq_ignore_ascii_case("end") {
            break;
        }
        keys.push(k.to_ascii_lowercase());
        rest = rest.get(len..).unwrap_or(&[]);
    }
    let has = |k: &str| keys.iter().any(|x| x == k);
    if has("evt") || has("format") {
        return Some(PropheseeFile::Raw);
    }
    let dat_title = first_line
        .as_deref()
        .is_some_and(|l| l.to_ascii_lowercase().starts_with("data file containing"));
    if dat_title || has("version") || has("width") || has("height") {
        return Some(PropheseeFile::Dat);
    }
    const RAW_KEYS: [&str; 8] = [
        "geometry",
        "plugin_name",
        "serial_number",
        "integrator_name",
        "camera_integrator_name",
        "system_id",
        "firmware_version",
        "sensor_generation",
    ];
    RAW_KEYS
        .iter()
        .any(|k| has(k))
        .then_some(PropheseeFile::Raw)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(bytes: &[u8]) -> Result<(Header, Vec<u8>), EventsError> {
        let mut src = ByteSource::new(bytes, Path::new("mem"));
        src.fill()?;
        let h = read_header(&mut src, Path::new("mem"), "prophesee_raw")?;
        src.fill()?;
        Ok((h, src.available().to_vec()))
    }

    #[test]
    fn new_style_header_ends_at_end_line() {
        let (h, rest) =
            parse(b"% evt 3.0\r\n% format EVT3;height=480;width=640\n% end\n%\x01\x02").unwrap();
        assert!(h.has_end_line);
        assert_eq!(h.get("evt"), Some("3.0"));
        assert_eq!(h.data_offset, 11 + 35 + 6);
        assert_eq!(rest, b"%\x01\x02");
        let l = raw_layout(&h, Path::new("mem")).unwrap();
        assert_eq!(l.encoding, RawEncoding::Evt3);
        assert_eq!((l.width, l.height), (Some(640), Some(480)));
    }

    #[test]
    fn old_style_header_ends_at_first_non_percent_byte() {
        let (h, rest) = parse(b"% Date 2020\n% evt 2.0\n\x00\x10\x00\x80").unwrap();
        assert!(!h.has_end_line);
        assert_eq!(h.get("date"), Some("2020"));
        assert_eq!(h.data_offset, 22);
        assert_eq!(rest.len(), 4);
        let l = raw_layout(&h, Path::new("mem")).unwrap();
        assert_eq!((l.encoding, l.width), (RawEncoding::Evt2, None));
    }

    #[test]
    fn binary_after_percent_is_data() {
        let (h, rest) = parse(b"% evt 2.0\n%\x00\x11\x80\n").unwrap();
        assert_eq!(h.entries.len(), 1);
        assert_eq!(rest, b"%\x00\x11\x80\n");
    }

    #[test]
    fn format_wins_over_geometry_and_evt() {
        let (h, _) = parse(b"% evt 3.0\n% geometry 320x240\n% format EVT21;endianness=legacy;width=1280;height=720\n% end\n").unwrap();
        let l = raw_layout(&h, Path::new("mem")).unwrap();
        assert_eq!(l.encoding, RawEncoding::Evt21 { legacy: true });
        assert_eq!((l.width, l.height), (Some(1280), Some(720)));
    }

    #[test]
    fn unknown_encoding_is_named() {
        let (h, _) = parse(b"% format EVT4;height=720;width=1280\n% end\n").unwrap();
        let e = raw_layout(&h, Path::new("mem")).unwrap_err();
        assert_eq!(e.kind(), "unsupported_encoding");
        assert!(e.to_string().contains("EVT4") && e.to_string().contains("EVT 3.0"));
        let (h, _) = parse(b"% evt 4.0\n% end\n").unwrap();
        assert_eq!(
            raw_layout(&h, Path::new("mem")).unwrap_err().kind(),
            "unsupported_encoding"
        );
        let (h, _) = parse(b"% date x\n% end\n").unwrap();
        assert_eq!(
            raw_layout(&h, Path::new("mem")).unwrap_err().kind(),
            "unsupported_encoding"
        );
    }

    #[test]
    fn endless_header_is_an_error_with_offset() {
        let mut bytes = Vec::new();
        while bytes.len() < 2 * MAX_HEADER_BYTES as usize {
            bytes.extend_from_slice(b"% key value value value\n");
        }
        let e = parse(&bytes).unwrap_err();
        assert_eq!(e.kind(), "header_too_long");
        assert!(e.offset().unwrap() <= MAX_HEADER_BYTES);
        let mut one_line = b"% ".to_vec();
        one_line.resize(3 << 20, b'a');
        assert_eq!(parse(&one_line).unwrap_err().kind(), "header_too_long");
    }

    #[test]
    fn bad_geometry_is_an_error() {
        let (h, _) = parse(b"% evt 3.0\n% geometry 640y480\n% end\n").unwrap();
        assert_eq!(
            raw_layout(&h, Path::new("mem")).unwrap_err().kind(),
            "bad_header"
        );
    }

    #[test]
    fn sniff_tells_raw_from_dat() {
        assert_eq!(sniff(b"% evt 3.0\n% end\n"), Some(PropheseeFile::Raw));
        assert_eq!(
            sniff(b"% Data file containing CD events.\n% Version 2\n\x00\x08"),
            Some(PropheseeFile::Dat)
        );
        assert_eq!(
            sniff(b"% plugin_name hal_plugin_gen3_fx3\n"),
            Some(PropheseeFile::Raw)
        );
        assert_eq!(sniff(b"%\x00\x01"), None);
        assert_eq!(sniff(b"\x89MCAP0\r\n"), None);
        assert_eq!(sniff(b""), None);
    }
}
