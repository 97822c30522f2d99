//! The command lines the manuals show, read from their fenced `sh` blocks, so that a test can hold
//! each one against the binary it names: every subcommand and flag exists and every value parses
//! (the binary is run with the doc's arguments and `--help` appended). The root crate checks
//! `rlattack`, the racecar crate `racecar` (it includes this file by path).

use std::path::Path;

/// The manuals (paths from the repository root).
pub const MANUALS: &[&str] = &[
    "README.md",
    "docs/api.md",
    "docs/attacks.md",
    "docs/policies.md",
    "docs/architecture.md",
    "docs/results.md",
    "docs/operations.md",
    "bench/README.md",
    "clients/racecar/README.md",
    "clients/python/README.md",
];

/// One invocation in a doc: where it stands and its arguments after the binary's name.
#[derive(Debug)]
pub struct DocCommand {
    pub file: String,
    pub line: usize,
    pub args: Vec<String>,
}

/// Every invocation of `bin` (as `bin`, `./target/release/bin` or `target/release/bin`) in the
/// `sh`/`bash` blocks of the manuals under `root`.
pub fn commands(root: &Path, bin: &str) -> Vec<DocCommand> {
    let mut out = Vec::new();
    for file in MANUALS {
        let text = std::fs::read_to_string(root.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        for (line, logical) in shell_lines(&text) {
            for segment in segments(&tokens(&logical)) {
                let mut words = segment.iter().skip_while(|w| is_assignment(w));
                let Some(program) = words.next() else { continue };
                if Path::new(program).file_name().and_then(|n| n.to_str()) == Some(bin) {
                    out.push(DocCommand { file: file.to_string(), line, args: words.cloned().collect() });
                }
            }
        }
    }
    out
}

/// The logical lines of the shell blocks (continuations joined), with the line each starts on.
fn shell_lines(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut in_block = false;
    let mut pending: Option<(usize, String)> = None;
    for (i, raw) in text.lines().enumerate() {
        let trimmed = raw.trim_start();
        if trimmed.starts_with("```") {
            in_block = !in_block && matches!(trimmed.trim_start_matches('`').trim(), "sh" | "bash" | "shell");
            continue;
        }
        if !in_block {
            continue;
        }
        let (start, mut acc) = pending.take().unwrap_or((i + 1, String::new()));
        match raw.trim_end().strip_suffix('\\') {
            Some(head) => {
                acc.push_str(head);
                acc.push(' ');
                pending = Some((start, acc));
            }
            None => {
                acc.push_str(raw);
                out.push((start, acc));
            }
        }
    }
    out
}

/// Shell words: quotes group and are removed, an unquoted `#` starts a comment; the operators
/// `&&`, `||`, `|`, `;`, `&`, `>`, `<` (and `2>`) are words of their own.
fn tokens(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut word = String::new();
    let mut in_word = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' | '"' => {
                in_word = true;
                for q in chars.by_ref() {
                    if q == c {
                        break;
                    }
                    word.push(q);
                }
            }
            '#' if !in_word => break,
            c if c.is_whitespace() => {
                if in_word {
                    out.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            '&' | '|' | ';' | '<' | '>' => {
                if in_word && !(c == '>' && word == "2") {
                    out.push(std::mem::take(&mut word));
                }
                word.clear();
                in_word = false;
                let mut op = c.to_string();
                if matches!(c, '&' | '|' | '>') && chars.peek() == Some(&c) {
                    op.push(chars.next().unwrap());
                }
                out.push(op);
            }
            c => {
                in_word = true;
                word.push(c);
            }
        }
    }
    if in_word {
        out.push(word);
    }
    out
}

/// The simple commands of a line, each cut at its first redirection.
fn segments(words: &[String]) -> Vec<Vec<String>> {
    let mut out = vec![Vec::new()];
    let mut redirected = false;
    for w in words {
        match w.as_str() {
            "&&" | "||" | "|" | ";" | "&" => {
                out.push(Vec::new());
                redirected = false;
            }
            ">" | ">>" | "<" => redirected = true,
            _ if !redirected => out.last_mut().unwrap().push(w.clone()),
            _ => {}
        }
    }
    out.retain(|s| !s.is_empty());
    out
}

fn is_assignment(word: &str) -> bool {
    word.split_once('=').is_some_and(|(name, _)| !name.is_empty() && name.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_'))
}

#[test]
fn the_reader_finds_commands_as_a_shell_would_split_them() {
    let doc = "text `racecar x`\n```sh\n# a comment racecar eval\nRAYON_NUM_THREADS=1 ./target/release/racecar train --task goal \\\n    --steps 5 # why\nrlattack serve --api-key \"$KEY\" & python3 x.py\ntarget/release/rlattack openapi > out.json\n```\n```text\nracecar eval --not-shell\n```\n";
    let lines = shell_lines(doc);
    assert_eq!(lines.len(), 4, "{lines:?}");
    let found: Vec<Vec<String>> = lines.iter().flat_map(|(_, l)| segments(&tokens(l))).collect();
    assert_eq!(found[0], ["RAYON_NUM_THREADS=1", "./target/release/racecar", "train", "--task", "goal", "--steps", "5"]);
    assert_eq!(found[1], ["rlattack", "serve", "--api-key", "$KEY"]);
    assert_eq!(found[2], ["python3", "x.py"]);
    assert_eq!(found[3], ["target/release/rlattack", "openapi"]);
    assert_eq!(lines[1].0, 4, "a command is reported at the line it starts on");
}
