//! `ereformer info --json` on every fixture against `shared/fixtures/EXPECTED.json`: the
//! per-topic facts for readable files, a non-zero exit with the error (after printing what it
//! could read) for damaged ones.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

fn fixtures() -> PathBuf {
    match std::env::var_os("EREFORMER_SHARED") {
        Some(d) => PathBuf::from(d).join("fixtures"),
        None => PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/fixtures"
        )),
    }
}

const KEYS: [&str; 15] = [
    "topic",
    "schema",
    "message_encoding",
    "encoding",
    "messages",
    "events",
    "on",
    "off",
    "triggers",
    "width",
    "height",
    "first_t_us",
    "last_t_us",
    "dropped",
    "schema_encoding",
];

#[test]
fn info_json_matches_expected_for_every_fixture() {
    let exp: Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("EXPECTED.json")).unwrap())
            .unwrap();
    let mut failures = Vec::new();
    for (name, e) in exp["files"].as_object().unwrap() {
        let out = Command::new(env!("CARGO_BIN_EXE_ereformer"))
            .args(["info", "--json"])
            .arg(fixtures().join(name))
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        let json: Value = match serde_json::from_str(&stdout) {
            Ok(j) => j,
            Err(err) => {
                failures.push(format!("{name}: stdout is not JSON ({err}): {stdout}"));
                continue;
            }
        };
        let outcome = e["outcome"].as_str().unwrap();
        if outcome == "error" {
            if out.status.success() {
                failures.push(format!("{name}: exit 0, expected an error"));
            }
            if !stderr.contains("error:") {
                failures.push(format!("{name}: no error on stderr: {stderr}"));
            }
            if json["error"]["kind"] != e["error"] {
                failures.push(format!(
                    "{name}: error {} expected {}",
                    json["error"], e["error"]
                ));
            }
            continue;
        }
        if !out.status.success() {
            failures.push(format!("{name}: exit {:?}: {stderr}", out.status));
            continue;
        }
        if outcome == "truncated" && !stderr.contains("warning: file is truncated") {
            failures.push(format!("{name}: no truncation warning: {stderr}"));
        }
        let got = json["topics"].as_array().cloned().unwrap_or_default();
        let want = e["topics"].as_array().unwrap();
        if got.len() != want.len() {
            failures.push(format!(
                "{name}: {} topics, expected {}",
                got.len(),
                want.len()
            ));
            continue;
        }
        for (g, w) in got.iter().zip(want) {
            for k in KEYS {
                if g.get(k) != w.get(k) {
                    failures.push(format!(
                        "{name}: {k} = {:?}, expected {:?}",
                        g.get(k),
                        w.get(k)
                    ));
                }
            }
        }
        if json["file"]
            .as_str()
            .is_none_or(|f| !f.ends_with(name.as_str()))
        {
            failures.push(format!("{name}: file = {}", json["file"]));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn info_table_and_topic_filter() {
    let file = fixtures().join("evt3_vga_cdr.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_ereformer"))
        .args(["info"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("/event_camera/events") && text.contains("640x480"),
        "{text}"
    );
    assert!(
        text.contains("events 65998 (on 21046, off 44952)"),
        "{text}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_ereformer"))
        .args(["info", "--topic", "/nope", "--json"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nope"));
}
