use cari::data::generate::wave_size;

#[test]
fn a_wave_covers_the_missing_rows_in_whole_thread_rounds() {
    assert_eq!(wave_size(200_000, 0, 0, 2), 2, "one episode per thread before any is seen");
    assert_eq!(wave_size(1_700, 600, 2, 2), 8, "1700 / 300 * 1.25 = 7.1, rounded up to 8");
    assert_eq!(wave_size(10, 3000, 3, 2), 2, "never less than one round of threads");
    assert_eq!(wave_size(200_000, 100, 10, 2), 32, "at most WAVE");
    assert_eq!(wave_size(5, 10, 1, 64), 64, "a round of threads beyond WAVE stays whole");
    assert_eq!(wave_size(5, 10, 1, 0), 1, "zero threads reads as one");
}
