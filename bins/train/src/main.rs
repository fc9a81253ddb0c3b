//! `train`: see `train --help`.

use std::process::ExitCode;

fn main() -> ExitCode {
    defgrasp_cli::ensure_omp_passive();
    defgrasp_cli::run_main("train", || Err(defgrasp_cli::anyhow::anyhow!("this stage is not built yet")))
}
