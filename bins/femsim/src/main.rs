//! `femsim`: see `femsim --help`.

use std::process::ExitCode;

fn main() -> ExitCode {
    defgrasp_cli::run_main("femsim", || Err(defgrasp_cli::anyhow::anyhow!("this stage is not built yet")))
}
