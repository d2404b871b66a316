//! The `tempo` binary: everything is in [`tempo::cli`].

fn main() {
    if let Err(e) = tempo::cli::main() {
        // One line, outermost context first (`error: --data DIR: made with another …`).
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
