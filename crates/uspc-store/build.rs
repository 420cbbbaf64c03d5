//! Build script of `uspc-store`: rebuild when a migration is added or changed, since
//! `sqlx::migrate!` embeds `migrations/` at compile time.

fn main() {
    println!("cargo:rerun-if-changed=../../migrations");
}
