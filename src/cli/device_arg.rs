//! `--device` of every command that runs a model: clap lists its values in
//! the help, and a bad value is refused with the same line
//! `DeviceChoice::parse` gives, before any file is read.

use crate::device::DeviceChoice;
use clap::builder::{PossibleValue, TypedValueParser};
use clap::error::ErrorKind;
use std::ffi::OsStr;

/// The value parser of `--device`: `auto`, `cpu`, `cpu-f16`, `cpu-bf16` or
/// `gpu`, kept
/// as text.
#[derive(Clone, Copy)]
pub struct DeviceArg;

impl TypedValueParser for DeviceArg {
    type Value = String;

    fn parse_ref(
        &self,
        _cmd: &clap::Command,
        _arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<String, clap::Error> {
        let s = value.to_string_lossy();
        DeviceChoice::parse(&s)
            .map(|_| s.to_string())
            .map_err(|e| clap::Error::raw(ErrorKind::InvalidValue, format!("{e}\n")))
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        Some(Box::new(
            [
                PossibleValue::new("auto").help(
                    "a hardware GPU if there is one, else the CPU \
                     (a software adapter only with FORCING_GPU_ALLOW_SOFTWARE=1)",
                ),
                PossibleValue::new("cpu").help("the CPU (faer)"),
                PossibleValue::new("cpu-f16").help(
                    "the CPU with weights rounded to f16: half the memory traffic, \
                     outputs a few 1e-4 off cpu's (AVX2 with F16C)",
                ),
                PossibleValue::new("cpu-bf16").help(
                    "the CPU with weights and inputs of every product rounded to bf16: \
                     up to twice the speed, outputs a few 1e-3 off cpu's (AVX-512 BF16)",
                ),
                PossibleValue::new("gpu")
                    .help("the best GPU adapter (wgpu), software ones included; fails without one"),
            ]
            .into_iter(),
        ))
    }
}
