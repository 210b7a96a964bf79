//! Progress bars on stderr for long work (hidden when stderr is not a terminal).

use indicatif::{ProgressBar, ProgressStyle};

pub fn bar(len: u64, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{msg}} [{{elapsed_precise}} < {{eta}}]"
        ))
        .expect("valid template"),
    );
    b
}

pub fn spinner(msg: String) -> ProgressBar {
    let b = ProgressBar::new_spinner();
    b.set_message(msg);
    b.enable_steady_tick(std::time::Duration::from_millis(200));
    b
}
