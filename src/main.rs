//! The `eapshape` command; all of it lives in [`eapshape::cli`].

fn main() -> std::process::ExitCode {
    eapshape::cli::main()
}
