//! How commands print a report on standard output: JSON, or the report's own table.

use anyhow::Result;
use serde::Serialize;

/// `value` as indented JSON, one line break after it.
pub fn print_json_pretty(value: &impl Serialize) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

/// `report` as indented JSON with `--json`, else its `table` (which ends its own lines).
pub fn print_report<R: Serialize>(report: &R, json: bool, table: impl FnOnce(&R) -> String) -> Result<()> {
    if json {
        print_json_pretty(report)
    } else {
        print!("{}", table(report));
        Ok(())
    }
}
