//! `vservo completions SHELL`: the shell's completion script on stdout.

use clap::CommandFactory;

/// Writes the completion script for `shell` to stdout, e.g.
/// `vservo completions bash > ~/.local/share/bash-completion/completions/vservo`.
pub fn run(shell: clap_complete::Shell) {
    clap_complete::generate(
        shell,
        &mut crate::Cli::command(),
        "vservo",
        &mut std::io::stdout(),
    );
}

/// `vservo completions`'s arguments.
#[derive(clap::Args)]
pub(crate) struct CompletionsArgs {
    #[arg(value_enum)]
    pub(crate) shell: clap_complete::Shell,
}
