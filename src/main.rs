//! The `farl` command-line tool: the library's [`farl::cli::main`].

fn main() -> anyhow::Result<()> {
    farl::cli::main()
}
