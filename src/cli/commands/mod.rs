pub mod export;
pub mod inspect;
pub mod live;
pub mod mock_balance;
pub mod plot_log;
pub mod replay;
pub mod run;
pub mod sim;
