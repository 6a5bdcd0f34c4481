//! Writes every ```rust block of the repository README into `$OUT_DIR/readme.rs`, each in a module
//! of its own, and a `run_all` that runs those not marked `no_run`.
use std::fmt::Write;

fn main() {
    let readme = concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md");
    println!("cargo:rerun-if-changed={readme}");
    let text = std::fs::read_to_string(readme).expect("README.md");
    let (mut out, mut calls, mut block, mut info) = (String::new(), String::new(), None::<String>, String::new());
    let mut n = 0;
    for line in text.lines() {
        match (&mut block, line.trim_start().strip_prefix("```")) {
            (None, Some(tag)) if tag.starts_with("rust") => {
                info = tag.to_string();
                block = Some(String::new());
            }
            (Some(code), Some(_)) => {
                writeln!(out, "#[allow(dead_code)]\nmod block{n} {{\n{code}\n}}").unwrap();
                if !info.contains("no_run") {
                    writeln!(calls, "    block{n}::main().expect(\"README block {n}\");").unwrap();
                }
                n += 1;
                block = None;
            }
            (Some(code), None) => {
                // The block's `fn main` is called from this crate's own main.
                code.push_str(&line.replacen("fn main(", "pub fn main(", usize::from(line.starts_with("fn main("))));
                code.push('\n');
            }
            _ => {}
        }
    }
    assert!(n > 0, "no rust blocks in README.md");
    writeln!(out, "pub const BLOCKS: usize = {n};\npub fn run_all() {{\n{calls}}}").unwrap();
    std::fs::write(std::path::Path::new(&std::env::var("OUT_DIR").unwrap()).join("readme.rs"), out).unwrap();
}
