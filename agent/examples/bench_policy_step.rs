//! Times the policy step's routines (`gcl::bench::run`), for development runs without the `gcl`
//! binary: `cargo run -p gcl --example bench_policy_step --locked -- [--json] [--repeats N]
//! [--seed S] [--em-iterations N] [--write-inputs DIR] [--inputs DIR]`.

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let mut opts = gcl::bench::BenchOptions::default();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |what: &str| args.next().ok_or_else(|| format!("{a} needs {what}"));
        let r: Result<(), String> = (|| {
            match a.as_str() {
                "--json" => opts.json = true,
                "--repeats" => opts.repeats = value("a count")?.parse().map_err(|e| format!("--repeats: {e}"))?,
                "--seed" => opts.seed = value("a seed")?.parse().map_err(|e| format!("--seed: {e}"))?,
                "--em-iterations" => {
                    opts.em_iterations = value("a count")?.parse().map_err(|e| format!("--em-iterations: {e}"))?
                }
                "--write-inputs" => opts.write_inputs = Some(PathBuf::from(value("a directory")?)),
                "--inputs" => opts.inputs = Some(PathBuf::from(value("a directory")?)),
                _ => return Err(format!("unknown argument {a}")),
            }
            Ok(())
        })();
        if let Err(e) = r {
            eprintln!("bench_policy_step: {e}");
            return ExitCode::from(2);
        }
    }
    match gcl::bench::run(&opts) {
        Ok(report) => {
            println!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("bench_policy_step: {e}");
            ExitCode::FAILURE
        }
    }
}
