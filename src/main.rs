//! The `farl` command-line tool. One module per subcommand under `cmd/`.

mod cmd;

use clap::Parser;

fn main() -> anyhow::Result<()> {
    farl::link_all();
    let cli = cmd::Cli::parse();
    cmd::run(cli)
}
