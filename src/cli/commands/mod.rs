pub mod mock_balance;
pub mod run;
pub mod sim;
