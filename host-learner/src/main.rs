//! `smoothrl`: the SmoothRL command-line tool.

fn main() -> anyhow::Result<()> {
    println!("smoothrl {}", env!("CARGO_PKG_VERSION"));
    println!("{}", host_learner::libtorch_summary());
    Ok(())
}
