//! The README's Rust example is `examples/readme_runtime.rs` between its
//! markers (so it compiles with every `cargo test`), and that example runs
//! the shipped policy through one simulated episode.

#[path = "../examples/readme_runtime.rs"]
mod readme_runtime;

use std::path::Path;
use std::process::Command;

fn readme_rust_block() -> String {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let start = text.find("```rust\n").expect("a rust block in the README") + 8;
    let end = start + text[start..].find("```").unwrap();
    text[start..end].to_string()
}

fn example_region() -> String {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/readme_runtime.rs"),
    )
    .unwrap();
    let start = text.find("// README begin\n").unwrap() + 16;
    let end = text.find("    // README end").unwrap();
    // The example's lines are indented one level inside `main`.
    text[start..end]
        .lines()
        .map(|l| l.strip_prefix("    ").unwrap_or(l))
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

#[test]
fn the_readme_example_is_the_examples_code() {
    assert_eq!(readme_rust_block(), example_region());
}

/// The example ends the process when the episode ends, so it runs in a
/// child: this test binary again, running only this test with the child
/// variable set.
#[test]
fn the_readme_example_runs_an_episode() {
    if std::env::var_os("FORCING_README_CHILD").is_some() {
        std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
        if let Err(e) = readme_runtime::main() {
            panic!("{e}");
        }
        return;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "the_readme_example_runs_an_episode",
            "--exact",
            "--nocapture",
        ])
        .env("FORCING_README_CHILD", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("episode over after"), "{stdout}");
}
