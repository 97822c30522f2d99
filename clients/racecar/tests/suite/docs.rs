//! The manuals' `racecar` command lines against the binary.

/// Every `racecar` command line the manuals show parses: its subcommand and flags exist and its
/// values are accepted (run with `--help` appended, which stops before any work).
#[test]
fn the_manuals_racecar_commands_parse() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let found = crate::doc_commands::commands(&root, "racecar");
    assert!(found.len() >= 20, "the manuals show racecar commands: {found:?}");
    for c in found {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_racecar")).args(&c.args).arg("--help").output().unwrap();
        assert!(out.status.success(), "{}:{}: racecar {}\n{}", c.file, c.line, c.args.join(" "), String::from_utf8_lossy(&out.stderr));
    }
}
