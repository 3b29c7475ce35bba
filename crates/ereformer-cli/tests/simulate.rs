//! `ereformer simulate` at a tiny size: it writes a sequence that `ereformer info` reads,
//! reports what it made, keeps existing outputs without --force, and makes numbered sets; a
//! reader that has gone away (`… | head`) does not crash it or `info`.

use std::process::Command;

use serde_json::Value;

fn ereformer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ereformer"))
}

const TINY: [&str; 6] = ["--resolution", "40x30", "--duration", "0.2", "--seed", "3"];

#[test]
fn simulate_writes_a_recording_info_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sim.mcap");
    let run = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(&out)
        .args(TINY)
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(
        stderr.contains("1 sequence") && stderr.contains("realtime"),
        "{stderr}"
    );
    let json: Value = serde_json::from_slice(&run.stdout).unwrap();
    let s = &json[0];
    assert_eq!(s["depth_frames"], 5, "{s}");
    assert_eq!(
        (s["width"].as_u64(), s["height"].as_u64()),
        (Some(40), Some(30))
    );
    let events = s["events"].as_u64().unwrap();
    assert!(events > 0);

    let info = ereformer()
        .args(["info", "--json"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let info: Value = serde_json::from_slice(&info.stdout).unwrap();
    let topics = info["topics"].as_array().unwrap();
    let ev = topics
        .iter()
        .find(|t| t["topic"] == "/davis/left/events")
        .unwrap();
    assert_eq!(ev["schema"], "dvs_msgs/EventArray");
    assert_eq!(ev["events"].as_u64(), Some(events));
    let depth = topics
        .iter()
        .find(|t| t["topic"] == "/davis/left/depth_image_raw")
        .unwrap();
    assert_eq!(depth["messages"], 5);

    // The output exists: refused without --force, replaced with it.
    let again = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(&out)
        .args(TINY)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("exists"));
    let forced = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(&out)
        .args(TINY)
        .args(["--force", "--quiet", "--profile", "ros2"])
        .output()
        .unwrap();
    assert!(
        forced.status.success(),
        "{}",
        String::from_utf8_lossy(&forced.stderr)
    );
}

#[test]
fn simulate_sets_and_bad_options() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let run = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(&set)
        .args([
            "--resolution",
            "24x18",
            "--duration",
            "0.1",
            "--sequences",
            "2",
            "-q",
        ])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(set.join("seq_0000.mcap").is_file() && set.join("seq_0001.mcap").is_file());

    for bad in [
        &["--resolution", "0x10"][..],
        &["--duration", "-1"],
        &["--threshold", "0"],
        &["--depth-hz", "0"],
    ] {
        let out = ereformer()
            .arg("simulate")
            .arg("-o")
            .arg(dir.path().join("bad.mcap"))
            .args(bad)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{bad:?} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{bad:?}: {err}");
    }
    assert!(!dir.path().join("bad.mcap").exists());
}

/// Runs `ereformer simulate -o OUT TINY ARGS --json` and returns its summaries and stderr.
fn simulate_json(out: &std::path::Path, args: &[&str]) -> (Value, String) {
    let run = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(out)
        .args(TINY)
        .args(args)
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    assert!(run.status.success(), "{args:?}: {stderr}");
    (serde_json::from_slice(&run.stdout).unwrap(), stderr)
}

#[test]
fn simulate_scenes_street_room_and_mixed() {
    let dir = tempfile::tempdir().unwrap();
    // --scene street is the default, byte for byte.
    let (default, street) = (
        dir.path().join("default.mcap"),
        dir.path().join("street.mcap"),
    );
    let (json, _) = simulate_json(&default, &[]);
    assert_eq!(json[0]["scene"], "street");
    simulate_json(&street, &["--scene", "street"]);
    assert!(std::fs::read(&default).unwrap() == std::fs::read(&street).unwrap());

    let room = dir.path().join("room.mcap");
    let (json, stderr) = simulate_json(&room, &["--scene", "room"]);
    assert_eq!(json[0]["scene"], "room", "{json}");
    assert!(stderr.contains("1 sequence (room)"), "{stderr}");
    assert!(json[0]["events"].as_u64().unwrap() > 0);
    assert!(std::fs::read(&room).unwrap() != std::fs::read(&default).unwrap());
    // --speed sets the room's pace too; without it the room walks at its own (0.8 m/s).
    let counts =
        |j: &Value| ["events", "on", "off", "rendered_frames"].map(|k| j[0][k].as_u64().unwrap());
    let (same, _) = simulate_json(
        &dir.path().join("same.mcap"),
        &["--scene", "room", "--speed", "0.8"],
    );
    assert_eq!(counts(&same), counts(&json));
    let (fast, _) = simulate_json(
        &dir.path().join("fast.mcap"),
        &["--scene", "room", "--speed", "1.1"],
    );
    assert_ne!(counts(&fast), counts(&json));

    // Mixed: seeds 3, 4, 5 are a room, a street, a room.
    let set = dir.path().join("set");
    let (json, stderr) = simulate_json(&set, &["--scene", "mixed", "--sequences", "3"]);
    let kinds: Vec<_> = json
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["scene"].as_str().unwrap().to_owned())
        .collect();
    assert_eq!(kinds, ["room", "street", "room"]);
    assert!(stderr.contains("(1 street, 2 room)"), "{stderr}");
    assert!(std::fs::read(set.join("seq_0000.mcap")).unwrap() == std::fs::read(&room).unwrap());

    let bad = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(dir.path().join("bad.mcap"))
        .args(["--scene", "attic"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
}

/// The write end of a pipe whose reader has already gone: a write to it fails with EPIPE at
/// once, deterministically (a real `… | head` closes its end at some point of the output).
fn closed_pipe() -> std::io::PipeWriter {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    writer
}

#[test]
fn a_closed_stdout_or_stderr_is_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("sim.mcap");
    // Results to a closed stdout, the report to a closed stderr: a quiet success, and the
    // recording written whole (the results are printed once it is).
    let run = ereformer()
        .arg("simulate")
        .arg("-o")
        .arg(&seq)
        .args(TINY)
        .arg("--json")
        .stdout(closed_pipe())
        .stderr(closed_pipe())
        .status()
        .unwrap();
    assert!(run.success(), "{run}");
    let info = ereformer()
        .args(["info", "--json"])
        .arg(&seq)
        .output()
        .unwrap();
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    let json: Value = serde_json::from_slice(&info.stdout).unwrap();
    assert!(
        json["topics"].as_array().is_some_and(|t| !t.is_empty()),
        "{json}"
    );

    // `info` to a closed stdout: nothing on stderr (no panic message), success.
    let run = ereformer()
        .args(["info", "--json"])
        .arg(&seq)
        .stdout(closed_pipe())
        .output()
        .unwrap();
    assert!(
        run.status.success() && run.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // A file it cannot read still fails, and says so on the stderr that is open.
    let missing = dir.path().join("missing.mcap");
    let run = ereformer()
        .args(["info"])
        .arg(&missing)
        .stdout(closed_pipe())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && stderr.contains("missing.mcap"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}
