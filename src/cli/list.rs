//! `farl list [--json]`: every registered plugin by kind, with its one-line summary.

use clap::Args;
use farl_core::registry::{self, PluginKind};

#[derive(Args, Debug)]
pub struct ListArgs {
    /// Print a JSON object `{"envs": [{"name", "summary"}], "critics": [...], ...}`.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ListArgs) -> anyhow::Result<()> {
    if args.json {
        let mut obj = serde_json::Map::new();
        for kind in PluginKind::ALL {
            let items = registry::list(kind)
                .into_iter()
                .map(|(name, summary)| serde_json::json!({ "name": name, "summary": summary }))
                .collect();
            obj.insert(kind.plural().to_string(), serde_json::Value::Array(items));
        }
        println!("{}", serde_json::to_string_pretty(&obj)?);
        return Ok(());
    }
    for kind in PluginKind::ALL {
        let items = registry::list(kind);
        println!("{} ({}):", kind.plural(), items.len());
        if items.is_empty() {
            println!("  (none registered)");
        }
        let width = items.iter().map(|(n, _)| n.len()).max().unwrap_or(0);
        for (name, summary) in items {
            println!("  {name:<width$}  {summary}");
        }
    }
    Ok(())
}
