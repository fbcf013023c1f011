#![no_std]
#![forbid(unsafe_code)]
pub mod placedb;
pub mod submap;
