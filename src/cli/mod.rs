//! The command line: clap arguments per subcommand and their conversion into the library's
//! option types (`args.rs`), what the binary prints (`output.rs`) and the signals it stops on
//! (`signal.rs`). `main.rs` only dispatches.

mod args;
mod output;
mod signal;

pub use self::args::*;
pub use self::output::{
    bar_message, grid_bar, print_cells, progress_bar, report, show_grid, OutputError,
};
pub use self::signal::{ctrl_c_watch, shutdown_signal};
