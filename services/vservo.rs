//! The `vservo` binary: a thin entry over `vservo-cli`.
fn main() -> std::process::ExitCode {
    vservo_cli::main()
}
