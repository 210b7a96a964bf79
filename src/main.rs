fn main() {
    std::process::exit(forcing::cli::main());
}
