fn main() {
    // Rust ignores SIGPIPE, so println! to a closed pipe (`forcing inspect
    // CK | head`) panics; a Unix tool ends quietly there instead.
    #[cfg(unix)]
    // SAFETY: restoring a signal's default action, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    std::process::exit(forcing::cli::main());
}
