fn main() -> std::process::ExitCode {
    tether_rig::cli::main()
}
