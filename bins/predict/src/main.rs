//! `predict`: see `predict --help`.

use std::process::ExitCode;

fn main() -> ExitCode {
    defgrasp_cli::ensure_omp_passive();
    defgrasp_cli::run_main("predict", || Err(defgrasp_cli::anyhow::anyhow!("this stage is not built yet")))
}
