//! Builds and runs the README's Rust examples (see build.rs).
include!(concat!(env!("OUT_DIR"), "/readme.rs"));

fn main() {
    run_all();
    println!("README: {BLOCKS} Rust blocks built, the runnable ones ran");
}
