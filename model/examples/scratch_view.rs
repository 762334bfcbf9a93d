use ofvl_model::synth::{SynthConfig, write_dataset};
fn main() {
    let config = SynthConfig {
        frames_per_sequence: 6,
        train_sequences: 1,
        test_sequences: 1,
        ..Default::default()
    };
    write_dataset(std::path::Path::new("/tmp/synthview"), 3, 7, &config, &|| {}).unwrap();
}
