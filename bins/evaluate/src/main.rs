//! `evaluate`: see `evaluate --help`.

use std::process::ExitCode;

fn main() -> ExitCode {
    defgrasp_cli::run_main("evaluate", || Err(defgrasp_cli::anyhow::anyhow!("this stage is not built yet")))
}
