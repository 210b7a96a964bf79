//! Every flag of every command says what it is: walks the command tree
//! (`forcing::cli::command()`), runs each command's `--help` through the
//! binary, and fails on an argument without a help line or a help line the
//! output lacks. `--device` lists its values; a mistyped flag keeps clap's
//! "a similar argument exists" tip, in one line.

mod common;

use common::forcing;

/// Every command path below `cmd`, `cmd` itself included.
fn walk(cmd: &clap::Command, path: Vec<String>, out: &mut Vec<(Vec<String>, clap::Command)>) {
    out.push((path.clone(), cmd.clone()));
    for sub in cmd.get_subcommands() {
        if sub.get_name() == "help" {
            continue;
        }
        let mut p = path.clone();
        p.push(sub.get_name().to_string());
        walk(sub, p, out);
    }
}

/// The help text clap prints as one paragraph: whitespace collapsed, so a
/// wrapped line still matches.
fn squash(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[test]
fn every_flag_of_every_command_has_a_help_line() {
    let mut root = forcing::cli::command();
    root.build();
    let mut all = Vec::new();
    walk(&root, Vec::new(), &mut all);
    assert!(all.len() > 20, "only {} commands found", all.len());
    let mut blank = Vec::new();
    let mut flags = 0;
    for (path, cmd) in &all {
        let mut args: Vec<&str> = path.iter().map(String::as_str).collect();
        args.push("--help");
        let (code, out, err) = forcing(&args);
        assert_eq!(code, 0, "{args:?}: {err}");
        let text = squash(&out);
        let about = cmd.get_about().map(|a| a.to_string()).unwrap_or_default();
        if !path.is_empty() {
            assert!(
                !about.trim().is_empty(),
                "'{}' has no description",
                path.join(" ")
            );
        }
        for arg in cmd.get_arguments() {
            flags += 1;
            let name = arg
                .get_long()
                .map(|l| format!("--{l}"))
                .unwrap_or_else(|| arg.get_id().to_string());
            let help = arg
                .get_long_help()
                .or(arg.get_help())
                .map(|h| h.to_string())
                .unwrap_or_default();
            if help.trim().is_empty() {
                blank.push(format!("forcing {} {name}", path.join(" ")));
                continue;
            }
            let first = squash(help.lines().next().unwrap());
            assert!(
                text.contains(&first),
                "forcing {} --help lacks the help of {name}: '{first}'",
                path.join(" ")
            );
        }
    }
    assert!(flags > 150, "only {flags} arguments found");
    assert!(
        blank.is_empty(),
        "arguments without help:\n{}",
        blank.join("\n")
    );
}

#[test]
fn device_lists_its_values_wherever_it_is_taken() {
    let mut root = forcing::cli::command();
    root.build();
    let mut all = Vec::new();
    walk(&root, Vec::new(), &mut all);
    let mut seen = 0;
    for (path, cmd) in &all {
        if !cmd.get_arguments().any(|a| a.get_long() == Some("device")) {
            continue;
        }
        seen += 1;
        let mut args: Vec<&str> = path.iter().map(String::as_str).collect();
        args.push("-h");
        let (code, out, _) = forcing(&args);
        assert_eq!(code, 0);
        assert!(
            squash(&out).contains("[possible values: auto, cpu, cpu-f16, cpu-bf16, gpu]"),
            "forcing {} -h: {out}",
            path.join(" ")
        );
    }
    assert!(seen >= 9, "--device found on {seen} commands");
    // A bad value is refused before anything is read, naming the values.
    let (code, _, err) = forcing(&["bench", "--device", "tpu"]);
    assert_eq!(code, 2);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("unknown device 'tpu' (expected cpu, cpu-f16, cpu-bf16, gpu or auto)"),
        "{err}"
    );
}

#[test]
fn usage_errors_keep_clap_tips_in_one_line() {
    let cases: [(&[&str], &str, &str); 4] = [
        (
            &[
                "init", "--config", "c.json", "--output", "o", "--seeed", "1",
            ],
            "tip: a similar argument exists: '--seed'",
            "see 'forcing init --help'",
        ),
        (
            &[
                "task",
                "dppo",
                "--checkpoint",
                "c",
                "--output",
                "o",
                "--credit",
                "shapd",
            ],
            "[possible values: outcome, shaped]; tip: a similar value exists: 'shaped'",
            "see 'forcing task dppo --help'",
        ),
        (
            &["task", "evl"],
            "similar subcommands exist",
            "see 'forcing task --help'",
        ),
        (
            &["init", "--output", "o"],
            "the following required arguments were not provided: --config <CONFIG>",
            "see 'forcing init --help'",
        ),
    ];
    for (args, tip, see) in cases {
        let (code, out, err) = forcing(args);
        assert_eq!(code, 2, "{args:?}");
        assert!(out.is_empty(), "{args:?} printed {out}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
        assert!(err.starts_with("error: "), "{err}");
        assert!(err.contains(tip), "{args:?}: '{err}' lacks '{tip}'");
        assert!(err.contains(see), "{args:?}: '{err}' lacks '{see}'");
    }
}
