pub mod mock_balance;
pub mod sim;
