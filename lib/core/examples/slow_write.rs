//! Writes a table slowly, batch by batch, through `TableWriter`, for the test that kills a
//! writer with SIGKILL mid-way (`tests/kill.rs`). Usage: `slow_write OUT.parquet BATCHES MILLIS`.

use defgrasp_core::io::{Location, TableWriter};
use defgrasp_core::schema::grasps::{self, GraspRow};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = Location::parse(&args[1]);
    let batches: u32 = args[2].parse().unwrap();
    let millis: u64 = args[3].parse().unwrap();
    let mut w = TableWriter::create(&out, grasps::spec().schema()).unwrap();
    for b in 0..batches {
        let rows: Vec<GraspRow> = (0..1000)
            .map(|i| GraspRow {
                object_id: format!("o{b}"),
                grasp_id: i,
                pose: [0.0; 16],
                width: 0.0,
                finger_q: [0.0; 2],
                contacts: [0.0; 6],
                status: "ok".into(),
            })
            .collect();
        w.write(&grasps::to_batch(&rows)).unwrap();
        eprintln!("batch {b}");
        std::thread::sleep(std::time::Duration::from_millis(millis));
    }
    w.finish().unwrap();
}
