//! `cargo bench --bench gpu -- [--device gpu|cpu|auto] [--models small,base]
//! [--batches 1,60] [--steps 200] [--repeats 3]`: the GPU-vs-CPU table of
//! `forcing::bench` without the CLI (used by `benches/gpu-check.sh`).

use forcing::bench::{run, BenchModel, BenchOptions};
use forcing::device::DeviceChoice;

fn parse(args: &[String]) -> forcing::Result<(DeviceChoice, BenchOptions)> {
    let mut device = DeviceChoice::Gpu;
    let mut opts = BenchOptions::default();
    let list = |v: &str| -> forcing::Result<Vec<usize>> {
        v.split(',')
            .map(|s| {
                s.parse()
                    .map_err(|_| forcing::Error::Msg(format!("not a number: '{s}'")))
            })
            .collect()
    };
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        // `cargo bench` passes --bench to every target.
        if flag == "--bench" {
            continue;
        }
        let Some(v) = it.next() else {
            return Err(forcing::Error::Msg(format!("{flag} needs a value")));
        };
        match flag.as_str() {
            "--device" => device = DeviceChoice::parse(v)?,
            "--models" => {
                opts.models = v
                    .split(',')
                    .map(BenchModel::parse)
                    .collect::<forcing::Result<_>>()?
            }
            "--batches" => opts.batches = list(v)?,
            "--steps" => opts.ddim_steps = list(v)?.first().copied().unwrap_or(200),
            "--repeats" => opts.repeats = list(v)?.first().copied().unwrap_or(3),
            _ => return Err(forcing::Error::Msg(format!("unknown flag {flag}"))),
        }
    }
    Ok((device, opts))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = parse(&args).and_then(|(device, opts)| run(device, &opts, &mut std::io::stdout()));
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
