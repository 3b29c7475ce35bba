//! Checkpoints that claim more than they hold (issue 19): stride-0 views of 2³¹ elements beside
//! the golden tiny weights, a used key with a huge claimed shape, a safetensors header naming
//! bytes past the end of its file. Each load runs in a child process under a 4 GiB address
//! limit, where an allocation of what the file claims would abort the process: every case must
//! end in a clear error or a normal load instead.

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use common::{golden, read_safetensors};
use ereformer_core::engine::{Engine, EngineError, LoadOptions};
use ereformer_core::weights::{
    save_safetensors, Checkpoint, StorageDtype, WeightsError, MAX_MATERIALISED_BYTES,
};

/// What `torch.zeros(1).expand(2**31)` declares.
const EXPANDED: u64 = 1 << 31;

/// Keys of the extra tensors, as the trainer writes them (the reader strips the prefix).
const UNUSED: [&str; 4] = [
    "transformerrecurrent.unused.expanded_0",
    "transformerrecurrent.unused.expanded_1",
    "transformerrecurrent.unused.expanded_2",
    "transformerrecurrent.unused.expanded_3",
];

/// A key the network reads, shape `[12, 12]` in the tiny weights.
const USED: &str = "GRViT_1.proj.weight";

// ---- writing torch's zip pickle ----------------------------------------------------------

/// The argument length of each protocol-2 (and -4) pickle opcode `torch.save` can emit: the
/// bytes after the opcode, given the bytes that follow it.
fn opcode_len(pkl: &[u8], at: usize) -> usize {
    let u32_at = |i: usize| u32::from_le_bytes(pkl[i..i + 4].try_into().unwrap()) as usize;
    match pkl[at] {
        // PROTO, BINPUT, BINGET, BININT1
        0x80 | b'q' | b'h' | b'K' => 1,
        b'M' => 2,
        b'r' | b'j' | b'J' => 4,
        b'G' | 0x95 => 8,
        // LONG1, SHORT_BINSTRING, SHORT_BINUNICODE, SHORT_BINBYTES
        0x8a | b'U' | 0x8c | b'C' => 1 + pkl[at + 1] as usize,
        // LONG4, BINSTRING, BINUNICODE, BINBYTES
        0x8b | b'T' | b'X' | b'B' => 4 + u32_at(at + 1),
        b'c' => {
            let module = pkl[at + 1..].iter().position(|&b| b == b'\n').unwrap() + 1;
            let name = pkl[at + 1 + module..]
                .iter()
                .position(|&b| b == b'\n')
                .unwrap()
                + 1;
            module + name
        }
        b'(' | b')' | b']' | b'}' | b'N' | 0x88 | 0x89 | b'R' | b'Q' | b'b' | 0x81 | b's'
        | b'u' | b'a' | b'e' | b't' | 0x85 | 0x86 | 0x87 | b'.' | 0x94 | 0x93 | b'l' | b'd'
        | b'o' | b'0' | b'2' | b'1' => 0,
        op => panic!("pickle opcode {op:#04x} at {at} is not one torch.save writes"),
    }
}

/// The offset just past the state dict's last SETITEMS: entries inserted there come after
/// the file's own, so a key given again there replaces the file's tensor.
fn end_of_state_dict(pkl: &[u8]) -> usize {
    let key = b"X\x0a\x00\x00\x00state_dict";
    let mut depth = 0usize;
    // Mark depth of the state dict's key, once seen; then whether its SETITEMS mark is open.
    let mut key_depth = None;
    let mut in_batch = false;
    let mut pos = 0;
    loop {
        let op = pkl[pos];
        let next = pos + 1 + opcode_len(pkl, pos);
        match op {
            b'X' if key_depth.is_none() && pkl[pos..].starts_with(key) => key_depth = Some(depth),
            b'(' => {
                if key_depth == Some(depth) {
                    in_batch = true;
                }
                depth += 1;
            }
            b't' | b'u' | b'e' | b'l' | b'd' | b'o' | b'1' => {
                depth -= 1;
                if in_batch && key_depth == Some(depth) {
                    assert_eq!(op, b'u', "the state dict's mark closes with SETITEMS");
                    in_batch = false;
                    // A dict of more than 1000 entries is pickled in several batches.
                    if pkl[next] != b'(' {
                        return next;
                    }
                }
            }
            b'.' => panic!("no state dict in the pickle"),
            _ => {}
        }
        pos = next;
    }
}

fn unicode(s: &str) -> Vec<u8> {
    let mut out = vec![b'X'];
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
    out
}

fn int(n: u64) -> Vec<u8> {
    match n {
        0..=0xff => vec![b'K', n as u8],
        0x100..=0xffff => [vec![b'M'], (n as u16).to_le_bytes().to_vec()].concat(),
        0x1_0000..=0x7fff_ffff => [vec![b'J'], (n as u32).to_le_bytes().to_vec()].concat(),
        // LONG1, two's complement little-endian with a clear top bit.
        _ => {
            let mut bytes = n.to_le_bytes().to_vec();
            while bytes.len() > 1 && bytes[bytes.len() - 1] == 0 && bytes[bytes.len() - 2] < 0x80 {
                bytes.pop();
            }
            if bytes[bytes.len() - 1] >= 0x80 {
                bytes.push(0);
            }
            [vec![0x8a, bytes.len() as u8], bytes].concat()
        }
    }
}

fn tuple(items: &[u64]) -> Vec<u8> {
    let mut out = vec![b'('];
    items.iter().for_each(|&n| out.extend(int(n)));
    out.push(b't');
    out
}

/// `torch._utils._rebuild_tensor_v2` of a float view over the one-element storage
/// `storage`, as `torch.save` pickles `torch.zeros(1).expand(...)`: offset 0, the claimed
/// shape and `stride` (zeros for an expanded view).
fn view(storage: &str, shape: &[u64], stride: &[u64]) -> Vec<u8> {
    let mut out = b"ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
    out.push(b'(');
    out.extend(unicode("storage"));
    out.extend_from_slice(b"ctorch\nFloatStorage\n");
    out.extend(unicode(storage));
    out.extend(unicode("cpu"));
    out.extend(int(1));
    out.extend_from_slice(b"tQ");
    out.extend(int(0));
    out.extend(tuple(shape));
    out.extend(tuple(stride));
    // requires_grad = False, backward hooks = OrderedDict()
    out.push(0x89);
    out.extend_from_slice(b"ccollections\nOrderedDict\n)R");
    out.extend_from_slice(b"tR");
    out
}

/// The golden tiny `.pth.tar` with `extra` (key, claimed shape) appended to its state dict,
/// each a stride-0 view of its own one-element storage, written to `out`.
fn golden_with_views(out: &Path, extra: &[(&str, Vec<u64>)]) {
    let extra: Vec<_> = extra
        .iter()
        .map(|(key, shape)| (*key, shape.clone(), vec![0; shape.len()]))
        .collect();
    golden_with_strided_views(out, &extra);
}

/// [`golden_with_views`] with the strides given: (key, shape, stride).
fn golden_with_strided_views(out: &Path, extra: &[(&str, Vec<u64>, Vec<u64>)]) {
    let mut archive = zip::ZipArchive::new(std::fs::File::open(golden("tiny.pth.tar")).unwrap())
        .expect("the golden checkpoint is a zip");
    let mut writer = zip::ZipWriter::new(std::fs::File::create(out).unwrap());
    let stored = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .with_alignment(64);
    let mut root = None;
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).unwrap();
        let name = entry.name().unwrap().into_owned();
        let Some(prefix) = name.strip_suffix("data.pkl") else {
            writer.raw_copy_file(entry).unwrap();
            continue;
        };
        let mut pkl = Vec::new();
        entry.read_to_end(&mut pkl).unwrap();
        let mut batch = vec![b'('];
        for (n, (key, shape, stride)) in extra.iter().enumerate() {
            batch.extend(unicode(key));
            batch.extend(view(&format!("hostile_{n}"), shape, stride));
        }
        batch.push(b'u');
        let at = end_of_state_dict(&pkl);
        pkl.splice(at..at, batch);
        writer.start_file(&name, stored).unwrap();
        writer.write_all(&pkl).unwrap();
        root = Some(prefix.to_owned());
    }
    let root = root.expect("the golden archive has a data.pkl");
    for n in 0..extra.len() {
        writer
            .start_file(format!("{root}data/hostile_{n}"), stored)
            .unwrap();
        writer.write_all(&0f32.to_le_bytes()).unwrap();
    }
    writer.finish().unwrap();
}

// ---- what a load must do -----------------------------------------------------------------

fn device() -> Device {
    Device::flex()
}

fn golden_input() -> Tensor<4> {
    let g = read_safetensors(&golden("tiny.golden.safetensors"));
    let t = &g["step0.input"];
    Tensor::from_data(TensorData::new(t.values.clone(), [1, 3, 48, 80]), &device())
}

fn step(mut engine: Engine) -> Vec<f32> {
    engine
        .step(golden_input())
        .unwrap()
        .into_data()
        .try_to_vec()
        .unwrap()
}

fn weights_error(result: Result<Engine, EngineError>) -> WeightsError {
    match result {
        Ok(_) => panic!("a hostile checkpoint loaded"),
        Err(EngineError::Weights(e)) => e,
        Err(e) => panic!("not a weights error: {e}"),
    }
}

fn scratch(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

/// Golden tiny plus four unused 2³¹-element views: the unused keys are reported as today
/// (a strict load names them, with the shapes they claim) and never read; without them the
/// same file gives the golden network's outputs exactly; converting it, which needs every
/// tensor, is refused at the cap.
#[test]
#[ignore = "run under an address limit by unused_expanded_views_are_never_materialised"]
fn child_unused_expanded_views() {
    let (_dir, path) = scratch("tiny-expanded.pth.tar");
    let extra: Vec<_> = UNUSED.iter().map(|k| (*k, vec![EXPANDED])).collect();
    golden_with_views(&path, &extra);

    let checkpoint = Checkpoint::open(&path).unwrap();
    assert_eq!(checkpoint.len(), 466 + 4);
    assert_eq!(
        checkpoint.shape("unused.expanded_0"),
        Some(&[EXPANDED as usize][..])
    );

    let err = weights_error(Engine::from_checkpoint(
        &checkpoint,
        &LoadOptions::default(),
        &device(),
    ));
    let WeightsError::UnexpectedKeys { count, keys, .. } = &err else {
        panic!("expected the unused keys to be named: {err}");
    };
    assert_eq!(*count, 4, "{err}");
    for (n, key) in keys.iter().enumerate() {
        assert_eq!(key, &format!("unused.expanded_{n} [2147483648]"), "{err}");
    }
    // `Engine::load` (what `ereformer infer --weights` calls) says the same.
    let again = weights_error(Engine::load(&path, &LoadOptions::default(), &device()));
    assert_eq!(again.to_string(), err.to_string());

    let mut trimmed = checkpoint.clone();
    for n in 0..4 {
        assert!(trimmed.remove(&format!("unused.expanded_{n}")));
    }
    let hostile = Engine::from_checkpoint(&trimmed, &LoadOptions::default(), &device()).unwrap();
    let reference =
        Engine::load(golden("tiny.pth.tar"), &LoadOptions::default(), &device()).unwrap();
    assert_eq!(step(hostile), step(reference));

    let out = path.with_extension("safetensors");
    let err = save_safetensors(&checkpoint, None, &out, StorageDtype::F32, false).unwrap_err();
    let WeightsError::OverCap {
        key, shape, cap, ..
    } = &err
    else {
        panic!("expected the cap to refuse the conversion: {err}");
    };
    assert!(key.starts_with("unused.expanded_"), "{err}");
    assert_eq!(shape, &vec![EXPANDED as usize]);
    assert_eq!(*cap, MAX_MATERIALISED_BYTES);
    let text = err.to_string();
    assert!(
        text.contains("tiny-expanded.pth.tar") && text.contains(key.as_str()),
        "{text}"
    );
    assert!(!out.exists(), "nothing is written when the cap refuses");
}

/// A key the network uses, claimed as a 2³¹-element view: a shape error naming the key and
/// both shapes, found before a byte of it is read. Asking for exactly the claimed shape is
/// refused by the cap instead of expanding the view.
#[test]
#[ignore = "run under an address limit by used_key_with_a_huge_claimed_shape_is_a_shape_error"]
fn child_used_key_with_a_huge_shape() {
    let (_dir, path) = scratch("tiny-huge-key.pth.tar");
    let huge = vec![1 << 16, 1 << 15];
    let used = format!("transformerrecurrent.{USED}");
    let extra = vec![
        (UNUSED[0], vec![EXPANDED]),
        (used.as_str(), huge.clone()),
        (UNUSED[2], vec![EXPANDED]),
        (UNUSED[3], vec![EXPANDED]),
    ];
    golden_with_views(&path, &extra);

    let err = weights_error(Engine::load(&path, &LoadOptions::default(), &device()));
    let WeightsError::ShapeMismatch {
        key,
        expected,
        found,
        ..
    } = &err
    else {
        panic!("expected a shape error: {err}");
    };
    assert_eq!(key, USED);
    assert_eq!(expected, &vec![12, 12]);
    assert_eq!(found, &vec![1 << 16, 1 << 15]);
    let text = err.to_string();
    assert!(
        text.contains("tiny-huge-key.pth.tar")
            && text.contains("[65536, 32768]")
            && text.contains("[12, 12]"),
        "{text}"
    );

    let checkpoint = Checkpoint::open(&path).unwrap();
    let err = checkpoint.read(USED, &[1 << 16, 1 << 15]).unwrap_err();
    assert!(
        matches!(&err, WeightsError::OverCap { key, bytes, .. } if key == USED && *bytes == 4 << 31),
        "{err}"
    );
    // Refused without being counted: the real tensors still read.
    let bias = checkpoint.read("GRViT_1.proj.bias", &[12]).unwrap();
    assert_eq!(bias.shape, vec![12]);
}

/// Views no file can back: a shape whose element count overflows 64 bits, and a contiguous
/// 2³¹-element view of a one-element storage. The reader refuses both when the file is opened,
/// before any allocation, naming the problem.
#[test]
#[ignore = "run under an address limit by views_the_file_cannot_back_are_refused_at_open"]
fn child_views_the_file_cannot_back() {
    let cases: [(&str, Vec<u64>, Vec<u64>, &str); 2] = [
        ("overflow", vec![1 << 40, 1 << 40], vec![0, 0], "overflow"),
        ("short-storage", vec![EXPANDED], vec![1], "declares 1"),
    ];
    for (name, shape, stride, says) in cases {
        let (_dir, path) = scratch(&format!("tiny-{name}.pth.tar"));
        golden_with_strided_views(&path, &[(UNUSED[0], shape, stride)]);
        let err = Checkpoint::open(&path).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, WeightsError::NotACheckpoint { .. }), "{text}");
        assert!(
            text.contains(&format!("tiny-{name}.pth.tar")) && text.contains(says),
            "{text}"
        );
        let err = weights_error(Engine::load(&path, &LoadOptions::default(), &device()));
        assert_eq!(err.to_string(), text);
    }
}

/// safetensors whose header puts a 1 GiB tensor in a file of a few hundred bytes.
fn safetensors_beyond_the_file(out: &Path) {
    let header = serde_json::json!({
        "transformerrecurrent.GRViT_1.proj.weight": {
            "dtype": "F32", "shape": [1 << 14, 1 << 14], "data_offsets": [0, 1u64 << 30]
        }
    })
    .to_string();
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(&[0u8; 64]);
    std::fs::write(out, bytes).unwrap();
}

#[test]
#[ignore = "run under an address limit by safetensors_header_beyond_the_file_is_an_error"]
fn child_safetensors_beyond_the_file() {
    let (_dir, path) = scratch("claims-too-much.safetensors");
    safetensors_beyond_the_file(&path);
    let err = Checkpoint::open(&path).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, WeightsError::Malformed { .. }), "{text}");
    assert!(
        text.contains("claims-too-much.safetensors")
            && text.contains("transformerrecurrent.GRViT_1.proj.weight")
            && text.contains("[16384, 16384]")
            && text.contains("holds only 64 bytes"),
        "{text}"
    );
    let err = weights_error(Engine::load(&path, &LoadOptions::default(), &device()));
    assert_eq!(err.to_string(), text);
}

/// The helper's own check: under the limit an allocation of 8 GiB really aborts the child,
/// so a child that passes above did not allocate what its file claimed.
#[test]
#[ignore = "run under an address limit by the_address_limit_turns_a_huge_allocation_into_an_abort"]
fn child_allocates_eight_gib() {
    let v = std::hint::black_box(vec![0u8; 8 << 30]);
    assert_eq!(v.len(), 8 << 30);
}

#[cfg(unix)]
mod under_address_limit {
    use super::common::{run_under_address_limit, FOUR_GIB};

    #[test]
    fn unused_expanded_views_are_never_materialised() {
        run_under_address_limit("child_unused_expanded_views", FOUR_GIB).assert_passed();
    }

    #[test]
    fn used_key_with_a_huge_claimed_shape_is_a_shape_error() {
        run_under_address_limit("child_used_key_with_a_huge_shape", FOUR_GIB).assert_passed();
    }

    #[test]
    fn views_the_file_cannot_back_are_refused_at_open() {
        run_under_address_limit("child_views_the_file_cannot_back", FOUR_GIB).assert_passed();
    }

    #[test]
    fn safetensors_header_beyond_the_file_is_an_error() {
        run_under_address_limit("child_safetensors_beyond_the_file", FOUR_GIB).assert_passed();
    }

    #[test]
    fn the_address_limit_turns_a_huge_allocation_into_an_abort() {
        let run = run_under_address_limit("child_allocates_eight_gib", FOUR_GIB);
        assert_eq!(run.signal(), Some(libc::SIGABRT), "{run:?}");
    }
}
