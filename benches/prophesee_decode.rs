//! Decode speed of the Prophesee RAW/DAT reader, one core, in memory, into batches.
//!
//! Each file's data words are repeated after its header until the buffer holds about 64 MiB,
//! then the whole buffer is decoded through `PropheseeStream` (header, read buffer, batches of
//! `MAX_BATCH_EVENTS`) again and again for at least `--seconds`. Prints one JSON object per
//! file: events/s by wall clock and by this thread's CPU time (on a shared machine the latter
//! is the one to compare), the input of `tools/bench/compare_prophesee_decoders.py --rust-json`.
//!
//! `cargo bench -p ereformer-core --bench prophesee_decode -- FILE... [--seconds 0.5]`
//! `cargo bench -p ereformer-core --bench prophesee_decode -- --stream BIG.raw`
//! (decodes one file from disk and reports the events and the peak RSS).

use std::path::Path;
use std::time::Instant;

use ereformer_core::events::formats::prophesee::PropheseeStream;
use ereformer_core::events::formats::EventStream;

/// CPU time of this thread in ns (Linux), so that a busy machine's other work does not count.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn decode_all(bytes: &[u8]) -> Result<u64, Box<dyn std::error::Error>> {
    let mut s = PropheseeStream::new(bytes, Path::new("<memory>"))?;
    let mut n = 0u64;
    while let Some(b) = s.next_batch()? {
        n += b.events.len() as u64;
    }
    Ok(n)
}

fn bench(path: &Path, seconds: f64) -> Result<String, Box<dyn std::error::Error>> {
    let file = std::fs::read(path)?;
    let probe = PropheseeStream::new(&file[..], path)?;
    let data_offset = usize::try_from(probe.data_offset())?;
    let encoding = probe.description().encoding.unwrap_or("dat");
    let word = match encoding {
        "evt3" => 2,
        "evt2" => 4,
        _ => 8,
    };
    let (head, data) = file.split_at(data_offset.min(file.len()));
    // Whole words only, so each copy starts on a word boundary.
    let data = &data[..data.len() / word * word];
    let copies = ((64usize << 20) / data.len().max(1)).max(1);
    let mut buf = head.to_vec();
    for _ in 0..copies {
        buf.extend_from_slice(data);
    }
    let per_pass = decode_all(&buf)?;
    let cpu0 = thread_cpu_ns();
    let start = Instant::now();
    let mut passes = 0u64;
    while passes == 0 || start.elapsed().as_secs_f64() < seconds {
        let n = decode_all(std::hint::black_box(&buf))?;
        assert_eq!(n, per_pass);
        passes += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    let cpu_secs = match (cpu0, thread_cpu_ns()) {
        (Some(a), Some(b)) if b > a => (b - a) as f64 / 1e9,
        _ => secs,
    };
    let events = per_pass * passes;
    let bytes = (buf.len() as u64 * passes) as f64;
    Ok(format!(
        "{{\"library\": \"ereformer (Rust)\", \"file\": {:?}, \"encoding\": {:?}, \"events_per_pass\": {per_pass}, \
         \"events\": {}, \"seconds\": {secs:.4}, \"cpu_seconds\": {cpu_secs:.4}, \"events_per_s\": {:.0}, \
         \"events_per_cpu_s\": {:.0}, \"bytes_per_cpu_s\": {:.0}}}",
        path.display().to_string(),
        encoding,
        events,
        events as f64 / secs,
        events as f64 / cpu_secs,
        bytes / cpu_secs
    ))
}

fn stream(path: &Path) -> Result<String, Box<dyn std::error::Error>> {
    let start = Instant::now();
    let mut s = ereformer_core::events::formats::prophesee::open(path)?;
    let (mut events, mut batches) = (0u64, 0u64);
    while let Some(b) = s.next_batch()? {
        events += b.events.len() as u64;
        batches += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(format!(
        "{{\"file\": {:?}, \"events\": {events}, \"batches\": {batches}, \"seconds\": {secs:.3}, \
         \"events_per_s\": {:.0}, \"peak_rss_kib\": {}}}",
        path.display().to_string(),
        events as f64 / secs,
        peak_rss_kib().map_or("null".to_string(), |k| k.to_string())
    ))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut seconds = 0.5;
    let mut files = Vec::new();
    let mut streamed = Vec::new();
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seconds" => seconds = args.next().ok_or("--seconds needs a value")?.parse()?,
            "--stream" => streamed.push(args.next().ok_or("--stream needs a file")?),
            // `cargo bench` passes this to every bench binary.
            "--bench" => {}
            _ => files.push(a),
        }
    }
    for f in &streamed {
        println!("{}", stream(Path::new(f))?);
    }
    for f in &files {
        println!("{}", bench(Path::new(f), seconds)?);
    }
    Ok(())
}
