//! Build script of the `uspc` package: rebuild when a migration is added, since
//! `sqlx::migrate!` embeds the `migrations/` folder at compile time.

fn main() {
    println!("cargo:rerun-if-changed=migrations");
}
